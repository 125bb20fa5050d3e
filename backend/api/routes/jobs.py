"""Training jobs: queue, follow, cancel."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from backend import models
from backend.api.deps import READ, TRAIN, RuntimeDep, SessionDep
from backend.schemas import ErrorBody, JobCreate, JobPublic, JobStatus, Page
from backend.services import jobs

router = APIRouter(prefix="/jobs", tags=["jobs"])


def public(db, job: models.TrainingJob) -> JobPublic:  # noqa: ANN001
    return JobPublic.model_validate(job, from_attributes=True).model_copy(
        update={"model_id": jobs.model_id_of(db, job.id)})


@router.post("", dependencies=[TRAIN], response_model=JobPublic, status_code=202,
             responses={404: {"model": ErrorBody}})
def create_job(db: SessionDep, rt: RuntimeDep, body: JobCreate) -> JobPublic:
    """Queue a training job on a dataset (which is frozen from now on)."""
    job = jobs.create(db, body, validate=not rt.settings.trainer_command)  # a custom trainer checks its own
    rt.queue.enqueue(job.id)  # if this fails the job stays queued and maintenance dispatches it later
    return public(db, job)


@router.get("", dependencies=[READ], response_model=Page[JobPublic])
def list_jobs(db: SessionDep, status: JobStatus | None = None, limit: Annotated[int, Query(ge=1, le=500)] = 50,
              offset: Annotated[int, Query(ge=0)] = 0) -> Page[JobPublic]:
    """Jobs, newest first."""
    rows, total = jobs.list_all(db, status, limit, offset)
    return Page[JobPublic](items=[public(db, j) for j in rows], total=total, limit=limit, offset=offset)


@router.get("/{job_id}", dependencies=[READ], response_model=JobPublic)
def get_job(db: SessionDep, job_id: int) -> JobPublic:
    """One job: status, stage, progress, metrics history, heartbeat, worker, error."""
    return public(db, jobs.get(db, job_id))


@router.post("/{job_id}/cancel", dependencies=[TRAIN], response_model=JobPublic,
             responses={409: {"model": ErrorBody}})
def cancel_job(db: SessionDep, job_id: int) -> JobPublic:
    """Cancel: a queued job at once, a running one as soon as its watcher sees it (its trainer is killed)."""
    return public(db, jobs.cancel(db, job_id))
