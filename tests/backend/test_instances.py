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
from backend.settings import Settings
from tests.backend.conftest import make_settings
from tests.backend.fakes import make_episode, spec_steps, upload
from tests.waiting import HANG_BOUND_S

ADMIN = "instances-admin-token-" + "x" * 24
NEVER_STALE = 3600.0
"""``stale_after_s`` in these tests: nothing here may be recovered by a heartbeat going stale."""


def bearer(token: str) -> dict:
    return {"Authorization": f"Bearer {token}"}


def service_settings(db_url: str, tmp_path: Path, **kw):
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


def queue_job(c, dataset_id: int, **overrides) -> int:
    r = c.post("/api/v1/jobs", json={"algorithm": "casog", "dataset_id": dataset_id, "preset": "smoke",
                                     "overrides": overrides, "seed": 1})
    assert r.status_code == 202, r.text
    return r.json()["id"]


def job_row(rt: Runtime, job_id: int) -> models.TrainingJob:
    with rt.sessions() as db:
        return jobs.get(db, job_id)


def wait_job(rt: Runtime, job_id: int, until, limit_s: float = HANG_BOUND_S) -> models.TrainingJob:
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


def test_a_job_whose_worker_process_is_gone_is_requeued_when_a_consumer_starts(service) -> None:
    from backend.worker import worker_id

    c, rt, ds = service
    host = socket.gethostname()
    orphan = queue_job(c, ds, **spec_steps(3))
    left_running(rt, orphan, f"{host}:{gone_pid()}:0badc0de:140000")
    earlier_me = queue_job(c, ds, **spec_steps(3))  # this pid, an earlier incarnation (container restart)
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


def test_a_job_interrupted_by_shutdown_is_resumed_by_the_next_start(service, db_url: str,
                                                                    tmp_path: Path) -> None:
    c, rt, ds = service
    job_id = queue_job(c, ds, **spec_steps(40))  # 0.05 s a step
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


# ---- the viewer and its proxy ------------------------------------------------------------------------


@pytest.fixture
def viewer(runtime: Runtime) -> Iterator:
    """This deployment's replay viewer (viser, a free port), on the ``runtime`` fixture's settings."""
    from backend.viewer.app import ReplayViewer

    v = ReplayViewer(runtime, "127.0.0.1", 0)
    try:
        yield v
    finally:
        v.stop()


def proxy_client(settings: Settings):
    from fastapi.testclient import TestClient

    from backend.app import create_app

    return TestClient(create_app(runtime=Runtime(settings)), headers=bearer(ADMIN))


def open_viewer(c) -> object:
    """The episode page's way in: a link, its ticket exchanged for the cookie, then the page."""
    ep = upload(c, [make_episode([0, 5, 1], seed=3, name="v")])["episode_ids"][0]
    url = c.get("/api/v1/viewer/link", params={"episode_id": ep}).json()["url"]
    r = c.get(url, follow_redirects=False)
    assert r.status_code == 303, r.text
    return c.get(r.headers["location"])


def test_the_proxy_shows_its_own_viewer_and_refuses_another_deployments(runtime: Runtime, viewer,
                                                                       db_url: str, tmp_path: Path) -> None:
    from starlette.testclient import WebSocketDenialResponse

    from backend.viewer import identity

    upstream = f"http://127.0.0.1:{viewer.port}"
    assert identity.probe(upstream, identity.instance_key(runtime.settings)) == "ours"
    # the same deployment (its settings: database, data folder): the viewer's page comes through
    ours = service_settings(db_url, tmp_path, viewer_upstream=upstream)
    assert identity.instance_key(ours) == identity.instance_key(runtime.settings)
    with proxy_client(ours) as c:
        page = open_viewer(c)
        assert page.status_code == 200 and "<title>Viser</title>" in page.text

    # another deployment on this machine (its own data folder and database) pointed at that port
    other_db = f"sqlite:///{tmp_path / 'other' / 'casog.db'}"
    (tmp_path / "other").mkdir()
    theirs = service_settings(other_db, tmp_path / "other", viewer_upstream=upstream)
    assert identity.probe(upstream, identity.instance_key(theirs)) == "foreign"
    with proxy_client(theirs) as c:
        page = open_viewer(c)
        assert page.status_code == 502 and page.json()["error"]["code"] == "viewer_mismatch", page.text
        assert "not this deployment's" in page.json()["error"]["message"]
        assert "Viser" not in page.text
        with pytest.raises(WebSocketDenialResponse) as denied:  # nor is its websocket relayed
            with c.websocket_connect("/viewer", headers={"origin": "http://testserver"}):
                pass
        assert denied.value.status_code == 502


def test_a_ticket_opens_once_and_stays_out_of_the_access_log(db_url: str, tmp_path: Path) -> None:
    import logging
    import threading

    import httpx
    import uvicorn

    from backend.app import create_app
    from tests.backend.test_cli import free_port

    rt = Runtime(service_settings(db_url, tmp_path, viewer_upstream=f"http://127.0.0.1:{free_port()}"))
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(create_app(runtime=rt), host="127.0.0.1", port=port, log_level="info",
                                           lifespan="on"))
    lines: list[str] = []

    class Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            lines.append(record.getMessage())

    access = logging.getLogger("uvicorn.access")
    keep = Keep()
    access.addHandler(keep)  # after uvicorn configured its loggers (in Config above)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        while not server.started and thread.is_alive():
            time.sleep(0.05)
        base = f"http://127.0.0.1:{port}"
        with httpx.Client(base_url=base, headers=bearer(ADMIN)) as api:
            ep = upload(api, [make_episode([0, 5, 1], seed=3, name="t")])["episode_ids"][0]
            url = api.get("/api/v1/viewer/link", params={"episode_id": ep}).json()["url"]
        ticket = url.split("ticket=")[1].split("&")[0]
        with httpx.Client(base_url=base) as browser:
            first = browser.get(url, follow_redirects=False)
            assert first.status_code == 303 and "ticket" not in first.headers["location"]
            assert first.headers["referrer-policy"] == "no-referrer"
        with httpx.Client(base_url=base) as replay:  # the same link again, e.g. from a log or the history
            again = replay.get(url, follow_redirects=False)
            assert again.status_code == 401 and "casog_viewer" not in again.cookies
    finally:
        server.should_exit = True
        thread.join(30)
        access.removeHandler(keep)
        rt.close()
    viewer_lines = [ln for ln in lines if '"GET /viewer/' in ln]
    assert len(viewer_lines) == 2, lines  # both requests are logged ...
    assert all("ticket=[redacted]" in ln for ln in viewer_lines), viewer_lines
    assert not any(ticket in ln for ln in lines)  # ... without the ticket


def child_env(settings: Settings) -> dict[str, str]:
    """The environment `casog serve` hands its viewer: the settings it runs on."""
    from tests.backend.test_cli import env_for

    return env_for(database_url=settings.database_url, data_dir=settings.data_dir, environment="development",
                   viewer_port=settings.viewer_port)


def test_casog_serves_viewer_must_bind_its_port_and_prove_itself(runtime: Runtime, viewer, db_url: str,
                                                                 tmp_path: Path) -> None:
    """The second instance's viewer cannot bind the port the first one's holds: an error, not a proxy to
    the first one's; with a free port it starts and proves itself with the key the service derives."""
    from backend.viewer import identity, process
    from tests.backend.test_cli import free_port

    (tmp_path / "second").mkdir()
    second = make_settings(f"sqlite:///{tmp_path / 'second' / 'casog.db'}", tmp_path / "second",
                           viewer_port=viewer.port)
    with pytest.raises(process.ViewerStartError, match=f"could not start on 127.0.0.1:{viewer.port}") as refused:
        process.start(second, env=child_env(second))
    assert "by another process" in str(refused.value) and "CASOG_VIEWER_PORT" in str(refused.value)

    free = second.model_copy(update={"viewer_port": free_port()})
    proc = process.start(free, env=child_env(free))
    try:
        assert proc.poll() is None
        assert identity.probe(free.resolved_viewer_upstream, identity.instance_key(free)) == "ours"
        assert identity.probe(free.resolved_viewer_upstream, identity.instance_key(runtime.settings)) == "foreign"
    finally:
        process.stop(proc)
