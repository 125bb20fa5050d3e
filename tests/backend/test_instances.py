"""Instances that cannot be confused, and jobs that outlive a restart:

- a job whose worker process is gone (Ctrl-C'd, killed) is re-queued when a consumer starts, without
  waiting ``stale_after_s``; a job given back on shutdown is resumed by the next start;
- the viewer proves itself to the ``/viewer/`` proxy: a proxy pointed at another deployment's viewer
  refuses; a viewer that cannot bind its port is an error, for ``casog serve`` too;
- viewer tickets are single-use and never written to the access log.

Storage is involved in all of them: SQLite and PostgreSQL.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import update

from backend import models
from backend.runtime import Runtime
from backend.services import jobs
from tests.backend.conftest import make_settings
from tests.backend.fakes import make_episode, upload

ADMIN = "instances-admin-token-" + "x" * 24
NEVER_STALE = 3600.0
"""``stale_after_s`` in these tests: nothing here may be recovered by a heartbeat going stale."""


def bearer(token: str) -> dict:
    return {"Authorization": f"Bearer {token}"}


def service_settings(db_url: str, tmp_path: Path, **kw):  # noqa: ANN003, ANN201
    return make_settings(db_url, tmp_path, environment="test", require_auth=True, admin_token=ADMIN,
                         stale_after_s=NEVER_STALE, **kw)


@pytest.fixture
def service(db_url: str, tmp_path: Path) -> Iterator[tuple]:
    """(client with the admin token, its runtime, a dataset id); no consumer runs until a test starts one."""
    from fastapi.testclient import TestClient

    from backend.app import create_app

    rt = Runtime(service_settings(db_url, tmp_path))
    try:
        with TestClient(create_app(runtime=rt), headers=bearer(ADMIN)) as c:
            upload(c, [make_episode([0, 0, 5], seed=1, name="e1"), make_episode([0, 1, 0, 0], seed=2, name="e2")])
            r = c.post("/api/v1/datasets", json={"name": f"ds-{uuid.uuid4().hex[:6]}"})
            assert r.status_code == 201, r.text
            yield c, rt, r.json()["id"]
    finally:
        rt.close()


def queue_job(c, dataset_id: int, **overrides) -> int:  # noqa: ANN001, ANN003
    r = c.post("/api/v1/jobs", json={"algorithm": "casog", "dataset_id": dataset_id, "preset": "smoke",
                                     "overrides": overrides, "seed": 1})
    assert r.status_code == 202, r.text
    return r.json()["id"]


def job_row(rt: Runtime, job_id: int) -> models.TrainingJob:
    with rt.sessions() as db:
        return jobs.get(db, job_id)


def wait_job(rt: Runtime, job_id: int, until, limit_s: float = 60.0) -> models.TrainingJob:  # noqa: ANN001
    """Poll until ``until(job)``; the limit only stops a hung test (the assertions after it decide)."""
    end = time.monotonic() + limit_s
    while not until(job := job_row(rt, job_id)) and time.monotonic() < end:
        time.sleep(0.1)
    return job


def invocations(rt: Runtime, job_id: int) -> list[dict]:
    path = rt.settings.resolved_work_dir / f"job-{job_id}" / "run" / "invocations.jsonl"
    return [json.loads(ln) for ln in path.read_text().splitlines()] if path.exists() else []


def gone_pid() -> int:
    """The pid of a process of this machine that has exited."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def left_running(rt: Runtime, job_id: int, worker: str, beat_s_ago: float = 10.0) -> None:
    """As a process that died mid-run leaves it: running, claimed by ``worker``, its last heartbeat
    ``beat_s_ago`` back (well inside ``stale_after_s``) — and its dispatch gone with it."""
    rt.queue.huey.flush()
    with rt.sessions() as db:
        assert jobs.claim(db, job_id, worker)
        db.execute(update(models.TrainingJob).where(models.TrainingJob.id == job_id)
                   .values(heartbeat_at=models.utcnow() - dt.timedelta(seconds=beat_s_ago)))
        db.commit()


# ---- jobs --------------------------------------------------------------------------------------------


def test_a_job_whose_worker_process_is_gone_is_requeued_when_a_consumer_starts(service) -> None:  # noqa: ANN001
    from backend.worker import worker_id

    c, rt, ds = service
    host = socket.gethostname()
    orphan = queue_job(c, ds, steps=3, sleep=0.01)
    left_running(rt, orphan, f"{host}:{gone_pid()}:0badc0de:140000")
    earlier_me = queue_job(c, ds, steps=3, sleep=0.01)  # this pid, an earlier incarnation (container restart)
    left_running(rt, earlier_me, f"{host}:{os.getpid()}:0badc0de:140000")
    elsewhere = queue_job(c, ds)  # another machine's worker: only its heartbeat going stale can tell
    left_running(rt, elsewhere, f"other-host-{uuid.uuid4().hex[:4]}:{gone_pid()}:0badc0de:1")
    alive = queue_job(c, ds)  # a live process of this machine (this one, as it is now)
    left_running(rt, alive, worker_id())
    just_beat = queue_job(c, ds)  # gone by its pid, but it heartbeat just now: left alone
    left_running(rt, just_beat, f"{host}:{gone_pid()}:0badc0de:1", beat_s_ago=0.0)

    assert sorted(rt.queue.recover_orphans()) == sorted([orphan, earlier_me])
    assert rt.queue.pending() == 2  # dispatched at once
    for job_id in (orphan, earlier_me):
        job = job_row(rt, job_id)
        assert job.status == "queued" and "is no longer running" in job.error, job.error
    for job_id in (elsewhere, alive, just_beat):
        assert job_row(rt, job_id).status == "running"

    rt.queue.huey.flush()
    with rt.sessions() as db:  # the dispatch was lost too: the consumer's start finds the orphan itself
        db.execute(update(models.TrainingJob).where(models.TrainingJob.id.in_([orphan, earlier_me]))
                   .values(status="running", worker=f"{host}:{gone_pid()}:0badc0de:1",
                           heartbeat_at=models.utcnow() - dt.timedelta(seconds=10)))
        db.commit()
    rt.queue.start_consumer()
    for job_id in (orphan, earlier_me):
        job = wait_job(rt, job_id, lambda j: j.status not in ("queued", "running"))
        assert job.status == "succeeded" and job.attempts == 2, (job.status, job.error)


def test_a_job_interrupted_by_shutdown_is_resumed_by_the_next_start(service, db_url: str,  # noqa: ANN001
                                                                    tmp_path: Path) -> None:
    c, rt, ds = service
    job_id = queue_job(c, ds, steps=40, sleep=0.05)
    rt.queue.start_consumer()
    job = wait_job(rt, job_id, lambda j: j.status == "running" and j.current_step >= 2)
    assert job.status == "running", job.status
    rt.queue.close()  # what Ctrl-C does to `casog serve` (the app's shutdown closes the queue)
    job = job_row(rt, job_id)
    assert job.status == "queued" and job.worker is None and "shut down" in job.error
    assert rt.queue.pending() == 1  # the dispatch is kept in the queue's file for the next start

    again = Runtime(service_settings(db_url, tmp_path))  # the restart: same database, data and queue files
    try:
        again.queue.start_consumer()
        job = wait_job(again, job_id, lambda j: j.status not in ("queued", "running"))
    finally:
        again.close()
    assert job.status == "succeeded" and job.attempts == 2, (job.status, job.error)
    first, second = invocations(rt, job_id)
    assert not first["resume"] and second["resume"]
