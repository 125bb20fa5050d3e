"""Training jobs: queue, follow, cancel, download the TensorBoard event files."""

from __future__ import annotations

from fastapi import APIRouter, Response
from sqlalchemy.orm import Session

from backend import models
from backend.api.deps import READ, TRAIN, RuntimeDep, SessionDep
from backend.api.params import IdPath, Limit, Offset, OptionalIdQuery, content_disposition
from backend.errors import responses
from backend.schemas.common import Page
from backend.schemas.jobs import JobCreate, JobPublic, JobStatus
from backend.services import interchange, jobs

router = APIRouter(prefix="/jobs", tags=["jobs"])


def public(db: Session, job: models.TrainingJob) -> JobPublic:
    return JobPublic.model_validate(job, from_attributes=True).model_copy(
        update={"model_id": jobs.model_id_of(db, job.id)})


@router.post("", dependencies=[TRAIN], response_model=JobPublic, status_code=202,
             responses=responses(404, descriptions={404: "no such dataset"}))
def create_job(db: SessionDep, rt: RuntimeDep, body: JobCreate) -> JobPublic:
    """Queue a training job on a dataset (which is frozen from now on)."""
    job = jobs.create(db, body)
    rt.queue.enqueue(job.id)  # if this fails the job stays queued and maintenance dispatches it later
    return public(db, job)


@router.get("", dependencies=[READ], response_model=Page[JobPublic])
def list_jobs(db: SessionDep, status: JobStatus | None = None, episode_id: OptionalIdQuery = None,
              limit: Limit = 50, offset: Offset = 0) -> Page[JobPublic]:
    """Jobs, newest first (``episode_id``: only jobs whose dataset holds that episode)."""
    rows, total = jobs.list_all(db, status, limit, offset, episode_id=episode_id)
    return Page[JobPublic](items=[public(db, j) for j in rows], total=total, limit=limit, offset=offset)


@router.get("/{job_id}", dependencies=[READ], response_model=JobPublic, responses=responses(404))
def get_job(db: SessionDep, job_id: IdPath) -> JobPublic:
    """One job: status, stage, progress, metrics history, heartbeat, worker, error."""
    return public(db, jobs.get(db, job_id))


@router.post("/{job_id}/cancel", dependencies=[TRAIN], response_model=JobPublic,
             responses=responses(404, 409, descriptions={409: "the job has finished"}))
def cancel_job(db: SessionDep, job_id: IdPath) -> JobPublic:
    """Cancel: a queued job at once, a running one as soon as its watcher sees it (its trainer is killed)."""
    return public(db, jobs.cancel(db, job_id))


@router.get("/{job_id}/tensorboard.zip", dependencies=[READ], response_class=Response,
            responses={200: {"content": {"application/zip": {}}}, **responses(404)})
def job_tensorboard(db: SessionDep, rt: RuntimeDep, job_id: IdPath) -> Response:
    """The job's TensorBoard event files, zipped: unpack and run ``tensorboard --logdir .``."""
    jobs.get(db, job_id)
    return Response(interchange.tensorboard_archive(rt.work, job_id),
                    media_type="application/zip",
                    headers={"Content-Disposition": content_disposition(f"job-{job_id}-tensorboard.zip")})
