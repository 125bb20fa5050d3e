"""Training-job state. The jobs table is the truth (status, progress, heartbeat, worker, error, and the run
spec: the resolved ``TrainConfig`` the trainer runs); the queue only carries job ids, so a job dispatched
twice runs once (claiming is a compare-and-set)."""

from __future__ import annotations

import datetime as dt
from collections.abc import Callable
from typing import Any, NamedTuple

from sqlalchemy import func, select, update
from sqlalchemy.orm import Session

from backend import models
from backend.errors import Conflict, InvalidInput, NotFound
from backend.schemas.jobs import JobCreate
from backend.services import datasets as datasets_service
from casog.train.config import TrainConfig, make_config

ACTIVE = ("queued", "running")


def resolve_spec(body: JobCreate) -> TrainConfig:
    """The job's run spec: the library's config of the algorithm under the preset, with the overrides and
    the seed — resolved once, here, and refused before anything is queued if the trainer would refuse it."""
    try:
        return make_config(body.algorithm, body.preset, body.overrides, seed=body.seed)
    except (ValueError, TypeError, KeyError, AttributeError) as e:
        raise InvalidInput(f"the trainer refuses this configuration: {e}", field="overrides") from None


def create(db: Session, body: JobCreate) -> models.TrainingJob:
    spec = resolve_spec(body)
    ds = datasets_service.get(db, body.dataset_id)
    datasets_service.freeze(db, ds)
    job = models.TrainingJob(algorithm=body.algorithm, dataset_id=ds.id, preset=body.preset,
                             overrides=body.overrides, seed=body.seed, config=spec.to_dict(), status="queued",
                             metrics=[])
    db.add(job)
    db.commit()
    return job


def run_spec(job: models.TrainingJob) -> TrainConfig:
    """What the job trains: its stored run spec. A job queued before the spec was stored (migration 0008)
    is resolved from its preset and overrides, as it was validated then."""
    if job.config is not None:
        return TrainConfig.from_dict(job.config)
    return make_config(job.algorithm, job.preset, job.overrides, seed=job.seed)


def get(db: Session, job_id: int) -> models.TrainingJob:
    job = db.get(models.TrainingJob, job_id)
    if job is None:
        raise NotFound(f"job {job_id} not found")
    return job


def list_all(db: Session, status: str | None, limit: int, offset: int,
             episode_id: int | None = None) -> tuple[list[models.TrainingJob], int]:
    """Jobs newest first; ``episode_id``: only those whose dataset holds that episode (the ones that will
    store its TD errors)."""
    J, DE = models.TrainingJob, models.DatasetEpisode
    q = select(J)
    if status:
        q = q.where(J.status == status)
    if episode_id is not None:
        q = q.where(J.dataset_id.in_(select(DE.dataset_id).where(DE.episode_id == episode_id)))
    total = db.scalar(select(func.count()).select_from(q.subquery())) or 0
    return list(db.scalars(q.order_by(models.TrainingJob.id.desc()).limit(limit).offset(offset))), total


def active_for_episode(db: Session, episode_id: int) -> list[models.TrainingJob]:
    """Queued or running jobs whose dataset holds the episode, oldest first: what will store its TD errors."""
    J, DE = models.TrainingJob, models.DatasetEpisode
    return list(db.scalars(select(J).where(J.status.in_(ACTIVE), J.dataset_id.in_(
        select(DE.dataset_id).where(DE.episode_id == episode_id))).order_by(J.id)))


def describe_state(job: models.TrainingJob) -> str:
    """``queued``, ``running (training, 40 %)``, ``running (evaluating in the simulator)``, ..."""
    if job.status != "running":
        return job.status
    stage = {"training": f"training, {100 * (job.progress or 0):.0f} %", "evaluating": "evaluating in the simulator",
             "td": "computing the TD errors"}.get(job.stage or "", f"{100 * (job.progress or 0):.0f} %")
    return f"running ({stage})"


def model_id_of(db: Session, job_id: int) -> int | None:
    return db.scalar(select(models.Model.id).where(models.Model.job_id == job_id))


def cancel(db: Session, job_id: int) -> models.TrainingJob:
    """A queued job is canceled at once; a running one is asked to stop (its watcher kills the trainer)."""
    job = get(db, job_id)
    if job.status not in ACTIVE:
        raise Conflict(f"job {job_id} is {job.status}; only queued or running jobs can be canceled")
    now = models.utcnow()
    done = db.execute(update(models.TrainingJob)
                      .where(models.TrainingJob.id == job_id, models.TrainingJob.status == "queued")
                      .values(status="canceled", finished_at=now, cancel_requested=True)).rowcount
    if not done:
        db.execute(update(models.TrainingJob).where(models.TrainingJob.id == job_id)
                   .values(cancel_requested=True))
    db.commit()
    db.refresh(job)
    return job


def claim(db: Session, job_id: int, worker: str) -> bool:
    """Take a queued job for ``worker``; false if another worker has it or it is no longer queued."""
    now = models.utcnow()
    J = models.TrainingJob
    n = db.execute(update(J).where(J.id == job_id, J.status == "queued", J.cancel_requested.is_(False))
                   .values(status="running", worker=worker, heartbeat_at=now, attempts=J.attempts + 1,
                           started_at=func.coalesce(J.started_at, now), error=None)).rowcount
    db.commit()
    return n == 1


class Beat(NamedTuple):
    """A heartbeat's answer: the job is still this worker's, and whether a cancel was asked for."""

    ours: bool
    cancel: bool


def heartbeat(db: Session, job_id: int, worker: str, **values: Any) -> Beat:
    """Record liveness and progress."""
    J = models.TrainingJob
    n = db.execute(update(J).where(J.id == job_id, J.worker == worker, J.status == "running")
                   .values(heartbeat_at=models.utcnow(), **values)).rowcount
    db.commit()
    cancel = bool(db.scalar(select(J.cancel_requested).where(J.id == job_id)))
    return Beat(n == 1, cancel)


def finish(db: Session, job_id: int, worker: str, status: str, error: str | None = None, **values: Any) -> bool:
    J = models.TrainingJob
    n = db.execute(update(J).where(J.id == job_id, J.worker == worker, J.status == "running")
                   .values(status=status, error=error, finished_at=models.utcnow(),
                           heartbeat_at=models.utcnow(), **values)).rowcount
    db.commit()
    return n == 1


def release(db: Session, job_id: int, worker: str, reason: str) -> bool:
    """Give a running job back to the queue (worker shutting down): it resumes from its checkpoint."""
    J = models.TrainingJob
    n = db.execute(update(J).where(J.id == job_id, J.worker == worker, J.status == "running")
                   .values(status="queued", worker=None, error=reason)).rowcount
    db.commit()
    return n == 1


def _take_back(db: Session, job: models.TrainingJob, now: dt.datetime, max_attempts: int, why: str) -> bool:
    """A running job whose worker is gone: queued again (canceled if asked, failed after ``max_attempts``);
    true if it is to be dispatched again. A compare-and-set on the heartbeat it was judged by."""
    J = models.TrainingJob
    if job.cancel_requested:
        values: dict[str, Any] = {"status": "canceled", "finished_at": now, "worker": None}
    elif job.attempts >= max_attempts:
        values = {"status": "failed", "finished_at": now, "worker": None,
                  "error": f"worker {job.worker} {why}; gave up after {job.attempts} attempts"}
    else:
        values = {"status": "queued", "worker": None, "error": f"worker {job.worker} {why}; re-queued"}
    n = db.execute(update(J).where(J.id == job.id, J.status == "running", J.worker == job.worker,
                                   J.heartbeat_at == job.heartbeat_at).values(**values)).rowcount
    return bool(n) and values["status"] == "queued"


def reap_orphans(db: Session, gone: Callable[[str], bool], beat_before: dt.datetime, max_attempts: int) -> list[int]:
    """Running jobs whose worker process is known to be gone (``gone(worker)``, e.g. a process of this
    machine that no longer exists: Ctrl-C'd or killed before it could give the job back) and whose last
    heartbeat is before ``beat_before``: taken back at once instead of after ``stale_after_s``.
    Returns the ids to dispatch again."""
    J = models.TrainingJob
    now = models.utcnow()
    requeue = [job.id for job in db.scalars(select(J).where(J.status == "running", J.heartbeat_at < beat_before))
               if job.worker and gone(job.worker)
               and _take_back(db, job, now, max_attempts, f"is no longer running (last heartbeat {job.heartbeat_at})")]
    db.commit()
    return requeue


def reap_stale(db: Session, stale_after_s: float, max_attempts: int) -> list[int]:
    """Running jobs whose heartbeat stopped: back to queued (or failed after ``max_attempts``).

    Returns the ids to dispatch again. Also returns queued jobs never picked up for ``stale_after_s``
    (their dispatch was lost, e.g. the queue was down): dispatching twice is harmless, claims are CAS.
    """
    J = models.TrainingJob
    now = models.utcnow()
    cutoff = now - dt.timedelta(seconds=stale_after_s)
    requeue = [job.id for job in db.scalars(select(J).where(J.status == "running", J.heartbeat_at < cutoff))
               if _take_back(db, job, now, max_attempts, f"stopped sending heartbeats at {job.heartbeat_at}")]
    lost = list(db.scalars(select(J.id).where(J.status == "queued", J.created_at < cutoff,
                                              (J.heartbeat_at.is_(None)) | (J.heartbeat_at < cutoff))))
    if lost:
        # heartbeat_at of a queued job = when it was last dispatched: at most one re-dispatch per period
        db.execute(update(J).where(J.id.in_(lost)).values(heartbeat_at=now))
    requeue.extend(i for i in lost if i not in requeue)
    db.commit()
    return requeue
