"""The commands as users run them: ``casog serve`` (migrates a fresh database on first start),
``casog upload DIR``, and ``casog worker`` killed mid-job (the job is re-queued and resumes)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import uuid
from pathlib import Path

import httpx
import pytest

from tests.backend.conftest import FAKE_POLICY_LOADER, FAKE_TRAINER
from tests.backend.fakes import make_episode, spec_steps
from tests.waiting import wait_until

ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def alive(pid: int) -> bool:
    """Running (a zombie left to an init that does not reap counts as dead)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False
    return "\tZ" not in next(ln for ln in status.splitlines() if ln.startswith("State:"))


def env_for(**values: str) -> dict:
    return {**os.environ, "PYTHONPATH": str(ROOT), **{f"CASOG_{k.upper()}": str(v) for k, v in values.items()}}


def test_serve_then_upload_a_folder(tmp_path: Path) -> None:
    from casog.data.dataset import write_dataset
    from casog.sim.phantom import Phantom

    folder = tmp_path / "demos"
    write_dataset(folder, [make_episode([0, 5, 0], operator="v1", seed=1, name="v1_01"),
                           make_episode([0, 0], operator="v1", seed=2, name="v1_02"),
                           make_episode([1, 0, 0, 0], operator="v2", seed=3, name="v2_01")], [Phantom.default()])
    port = free_port()
    env = env_for(data_dir=tmp_path / "data", database_url=f"sqlite:///{tmp_path / 'fresh.db'}",
                  require_auth="false")  # off explicitly: allowed on the loopback default host
    server = subprocess.Popen([sys.executable, "-m", "casog.cli", "serve", "--no-viewer", "--port", str(port),
                               "--log-level", "warning"], cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        def ready() -> bool:
            assert server.poll() is None, server.stdout.read().decode()
            try:
                return httpx.get(f"{url}/readyz", timeout=2).status_code == 200
            except httpx.HTTPError:
                return False

        wait_until("casog serve to become ready", ready, every=0.3)
        cmd = [sys.executable, "-m", "casog.cli", "upload", str(folder), "--url", url]
        first = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
        assert first.returncode == 0, first.stderr
        assert "v1 @ default: session" in first.stdout + first.stderr
        again = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
        assert again.returncode == 0 and "already stored" in again.stdout + again.stderr
        page = httpx.get(f"{url}/api/v1/episodes").json()
        assert page["total"] == 3
        stats = httpx.get(f"{url}/api/v1/operators/stats").json()
        assert [r["operator"] for r in stats["operators"]] == ["v1", "v2"]

        (folder / "broken.npz").write_bytes(b"junk")
        bad = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
        assert bad.returncode == 2 and "broken.npz" in bad.stderr
    finally:
        server.send_signal(signal.SIGINT)
        server.wait(20)


def test_killed_worker_job_is_requeued_and_resumed(db_url: str, tmp_path: Path, redis_url: str) -> None:
    from fastapi.testclient import TestClient

    from backend.app import create_app
    from backend.runtime import Runtime
    from tests.backend.conftest import make_settings
    from tests.backend.fakes import upload

    queue_name = f"casog-test-{uuid.uuid4().hex}"
    values = dict(database_url=db_url, data_dir=tmp_path / "data", queue_url=redis_url, queue_name=queue_name,
                  heartbeat_interval_s=0.2, stale_after_s=1.5, maintenance_every_s=0.5)
    settings = make_settings(db_url, tmp_path, **{k: v for k, v in values.items() if k != "database_url"})
    rt = Runtime(settings)
    worker = None
    try:
        with TestClient(create_app(runtime=rt)) as client:
            upload(client, [make_episode([0, 5, 0], seed=1)])
            ds = client.post("/api/v1/datasets", json={"name": "d"}).json()["id"]
            job = client.post("/api/v1/jobs", json={"dataset_id": ds, "overrides": spec_steps(30)}).json()
            env = env_for(**values, trainer_command=json.dumps(FAKE_TRAINER), policy_loader=FAKE_POLICY_LOADER)
            env["FAKE_TRAINER_SLEEP"] = "0.1"
            worker = subprocess.Popen([sys.executable, "-m", "casog.cli", "worker"], env=env, cwd=tmp_path,
                                      stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
            def three_steps() -> dict | None:
                j = client.get(f"/api/v1/jobs/{job['id']}").json()
                assert worker.poll() is None, (j, worker.poll(), worker.stdout.read().decode())
                return j if j["current_step"] >= 3 else None

            j = wait_until("the worker's trainer to run 3 steps", three_steps, every=0.1)
            assert j["worker"].split(":")[1] == str(worker.pid)
            worker.send_signal(signal.SIGKILL)  # no clean-up of any kind
            worker.wait(10)
            run = settings.resolved_work_dir / f"job-{job['id']}" / "run"
            first_pid = json.loads((run / "invocations.jsonl").read_text().splitlines()[0])["pid"]
            # the trainer dies with its worker (PR_SET_PDEATHSIG): the kernel's signal, awaited, not a nap
            wait_until("the trainer to die with its worker", lambda: not alive(first_pid), every=0.05)

            rt.queue.start_consumer()  # another worker: its maintenance notices the stale heartbeat
            j = wait_until("the re-queued job to finish", lambda: (j := client.get(f"/api/v1/jobs/{job['id']}").json())[
                "status"] not in ("queued", "running") and j)
            assert j["status"] == "succeeded" and j["attempts"] == 2, (j["error"], j["attempts"], j["log_tail"] if "log_tail" in j else "")
            runs = [json.loads(ln) for ln in (run / "invocations.jsonl").read_text().splitlines()]
            assert [r["resume"] for r in runs] == [False, True]
            steps = [m["step"] for m in j["metrics"]]
            assert steps == list(range(1, 31))  # resumed from the checkpoint: no step trained twice
    finally:
        if worker is not None and worker.poll() is None:
            worker.kill()
        rt.queue.huey.flush()
        rt.close()


def test_serve_starts_up_once_then_seeds_then_serves(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`casog serve --seed-demo` migrates, registers the default phantom, recovers journals and syncs the
    policy exactly once (the app's lifespan does not repeat what bootstrap ran), seeds after the migration
    and prints a sign-in token that the served app accepts."""
    import re

    import uvicorn
    from fastapi.testclient import TestClient
    from typer.testing import CliRunner

    from backend import bootstrap, migrate
    from backend.policy import PolicyServer
    from backend.runtime import Runtime
    from backend.services import phantoms
    from casog.cli import app

    events: list[str] = []

    def counted(name: str, fn):
        def wrapper(*args, **kwargs):
            events.append(name)
            return fn(*args, **kwargs)
        return wrapper

    monkeypatch.setattr(migrate, "upgrade", counted("migrate", migrate.upgrade))
    monkeypatch.setattr(phantoms, "register", counted("phantom", phantoms.register))
    monkeypatch.setattr(Runtime, "recover", counted("recover", Runtime.recover))
    monkeypatch.setattr(PolicyServer, "sync", counted("sync", PolicyServer.sync))
    monkeypatch.setattr(bootstrap, "seed_demo", lambda rt: events.append("seed"))  # the real one: test below
    monkeypatch.setattr(bootstrap, "queue_demo_job", counted("demo job", bootstrap.queue_demo_job))
    answers = {}

    def fake_run(asgi, host: str, port: int, log_level: str) -> None:
        with TestClient(asgi, base_url=f"http://{host}:{port}") as client:  # runs the lifespan, as uvicorn would
            events.append("serving")
            token = (tmp_path / "data" / "signin.token").read_text().strip()
            answers["token"] = token
            answers["whoami"] = client.get("/api/v1/auth/whoami", headers={"Authorization": f"Bearer {token}"})

    monkeypatch.setattr(uvicorn, "run", fake_run)
    env = {"CASOG_DATA_DIR": str(tmp_path / "data"), "CASOG_DATABASE_URL": f"sqlite:///{tmp_path / 'casog.db'}",
           "CASOG_REQUIRE_AUTH": "true", "CASOG_ADMIN_TOKEN": None, "CASOG_QUEUE_URL": None,
           "CASOG_EMBEDDED_WORKER": "false"}
    r = CliRunner().invoke(app, ["serve", "--no-viewer", "--seed-demo"], env=env)
    assert r.exit_code == 0, (r.output, r.exception)
    assert events == ["migrate", "phantom", "recover", "sync", "seed", "demo job", "serving"]
    assert re.search(r"#token=(casog_\S+)", r.output).group(1) == answers["token"]  # the banner's link
    assert answers["whoami"].status_code == 200 and answers["whoami"].json()["scopes"] == ["admin"]


def test_seed_demo_loads_the_synthetic_volunteers(tmp_path: Path) -> None:
    from backend.app import startup
    from backend.bootstrap import seed_demo
    from backend.runtime import Runtime
    from backend.schemas.episodes import EpisodeFilter
    from backend.services import episodes
    from tests.backend.conftest import make_settings

    rt = Runtime(make_settings(f"sqlite:///{tmp_path / 'seed.db'}", tmp_path))  # fresh: startup migrates
    try:
        startup(rt)
        seed_demo(rt)
        with rt.sessions() as db:
            table = episodes.operator_stats(db, EpisodeFilter())
        assert len(table.operators) == 7 and table.overall.episodes == 42
    finally:
        rt.close()


def test_serve_seed_demo_queues_one_demo_job_and_it_stores_td_errors(db_url: str, tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """`casog serve --seed-demo` queues one training job on the demo dataset (preset smoke) — exactly once:
    a restart against the same data does not queue another. Run by the worker in-process (fake trainer),
    it stores TD errors for every demo episode; until then the viewer's note names the job, after it the
    model."""
    import threading

    import uvicorn
    from fastapi.testclient import TestClient
    from sqlalchemy import func, select
    from typer.testing import CliRunner

    from backend import bootstrap, models
    from backend.app import create_app
    from backend.runtime import Runtime
    from backend.services import datasets, episodes
    from backend.viewer import data as viewer_data
    from backend.worker import run_job
    from casog.cli import app
    from tests.backend.conftest import make_settings

    monkeypatch.setattr(uvicorn, "run", lambda *a, **kw: None)
    env = {"CASOG_DATA_DIR": str(tmp_path / "data"), "CASOG_DATABASE_URL": db_url, "CASOG_REQUIRE_AUTH": "true",
           "CASOG_ADMIN_TOKEN": None, "CASOG_QUEUE_URL": None, "CASOG_EMBEDDED_WORKER": "false",
           "CASOG_TRAINER_COMMAND": json.dumps(FAKE_TRAINER)}
    rt = Runtime(make_settings(db_url, tmp_path))  # the same database and data folder as the serves
    try:
        def jobs_now() -> list[models.TrainingJob]:
            with rt.sessions() as db:
                return list(db.scalars(select(models.TrainingJob).order_by(models.TrainingJob.id)))

        first = CliRunner().invoke(app, ["serve", "--no-viewer", "--seed-demo"], env=env)
        assert first.exit_code == 0, (first.output, first.exception)
        [job] = jobs_now()
        assert f"demo training job {job.id} queued" in first.output, first.output
        with rt.sessions() as db:
            ds = datasets.by_name(db, bootstrap.DEMO_DATASET)
            assert (job.dataset_id, job.algorithm, job.preset, job.status) == (ds.id, "casog", "smoke", "queued")
            assert ds.frozen_at is not None and datasets.count(db, ds.id) == 42
            demo = datasets.episode_ids(db, ds.id)
            assert viewer_data.no_td_errors_note(db, demo[0]).startswith(
                f"**No TD errors yet** for episode {demo[0]}: training job {job.id} (casog, preset smoke, "
                f"dataset “{viewer_data.plain(bootstrap.DEMO_DATASET)}”) is queued.")

        again = CliRunner().invoke(app, ["serve", "--no-viewer", "--seed-demo"], env=env)
        assert again.exit_code == 0, (again.output, again.exception)
        assert [j.id for j in jobs_now()] == [job.id], again.output  # no second job
        assert f"queued at the first start (job {job.id}, queued); not again" in again.output, again.output
        with rt.sessions() as db:
            assert db.scalar(select(func.count()).select_from(models.Dataset)) == 1
            assert db.scalar(select(func.count()).select_from(models.Episode)) == 42
        with TestClient(create_app(runtime=rt)) as client:  # the jobs that will store an episode's TD errors
            assert [j["id"] for j in client.get("/api/v1/jobs", params={"episode_id": demo[0]}).json()["items"]] \
                == [job.id]
            assert client.get("/api/v1/jobs", params={"episode_id": 999_999}).json()["total"] == 0

        run_job(rt, job.id, threading.Event())  # the worker's task, in this process
        [job] = jobs_now()
        assert job.status == "succeeded", job.error
        with rt.sessions() as db:
            [model] = db.scalars(select(models.Model).where(models.Model.job_id == job.id))
            for eid in demo:
                [(scored, n)] = episodes.td_models(db, eid)
                assert scored.id == model.id and n == episodes.get(db, eid).length
            assert viewer_data.no_td_errors_note(db, demo[0]) == (
                f"Episode {demo[0]} has TD errors under {viewer_data.plain('casog:v1')}: choose one under TD model.")
    finally:
        rt.close()


def test_serve_seed_demo_on_a_fresh_checkout(tmp_path: Path) -> None:
    """`casog serve --seed-demo` in an empty folder with auth on: migrates, registers the default phantom,
    loads the 42 synthetic episodes, prints the URL and a one-time admin token, and runs jobs itself."""
    import re

    port = free_port()
    env = env_for(environment="test", require_auth="true", trainer_command=json.dumps(FAKE_TRAINER),
                  policy_loader=FAKE_POLICY_LOADER, eval_episodes=2, viewer_port=free_port())
    env = {k: v for k, v in env.items() if k not in ("CASOG_DATABASE_URL", "CASOG_DATA_DIR", "CASOG_ADMIN_TOKEN")}
    log = tmp_path / "serve.log"
    with log.open("wb") as out:
        server = subprocess.Popen([sys.executable, "-m", "casog.cli", "serve", "--seed-demo", "--port", str(port),
                                   "--log-level", "warning"], cwd=tmp_path, env=env, stdout=out,
                                  stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        # seeding, the viewer's start and the demo training job (run first) on a busy 2-core machine
        def printed() -> bool:
            assert server.poll() is None, log.read_text()
            return "auth:" in log.read_text()

        wait_until("casog serve to print its addresses", printed)
        text = log.read_text()
        assert f"open {url}/ui/signin.html#token=" in text and f"{url}/docs" in text, text
        assert "embedded consumer" in text and "auth:     on" in text, text
        assert f"viewer:   {url}/viewer/ (proxied; viser process" in text, text
        assert (tmp_path / "data" / "casog.db").is_file()  # the default: ./data/ of the working folder
        token = re.search(rf"open {url}/ui/signin\.html#token=(casog_\S+)", text).group(1)
        auth = {"Authorization": f"Bearer {token}"}
        def ready() -> bool:
            assert server.poll() is None, log.read_text()
            try:
                return httpx.get(f"{url}/readyz", timeout=2).status_code == 200
            except httpx.HTTPError:
                return False

        wait_until("casog serve to become ready", ready)
        assert httpx.get(f"{url}/api/v1/episodes").status_code == 401
        # the pages and the replay viewer come with it; the viewer only behind a ticket
        assert "Sign in" in httpx.get(f"{url}/ui/signin.html").text
        assert httpx.get(f"{url}/viewer/").status_code == 401
        link = httpx.get(f"{url}/api/v1/viewer/link", params={"episode_id": 1}, headers=auth).json()["url"]
        # the viewer process may still be starting: 502 until it listens
        viewer = wait_until("the replay viewer to answer", lambda: (
            v := httpx.get(f"{url}{link}", follow_redirects=True)).status_code != 502 and v, every=0.3)
        assert viewer.status_code == 200 and "<html" in viewer.text.lower(), viewer.text[:300]
        page = httpx.get(f"{url}/api/v1/episodes", headers=auth).json()
        assert page["total"] == 42
        assert [p["id"] for p in httpx.get(f"{url}/api/v1/phantoms", headers=auth).json()] == ["default"]
        ds = httpx.post(f"{url}/api/v1/datasets", json={"name": "demo"}, headers=auth).json()["id"]
        job = httpx.post(f"{url}/api/v1/jobs", json={"dataset_id": ds, "overrides": spec_steps(2)},
                         headers=auth).json()
        job = wait_until("the job to finish", lambda: (j := httpx.get(f"{url}/api/v1/jobs/{job['id']}", headers=auth)
                                                        .json())["status"] not in ("queued", "running") and j)
        assert job["status"] == "succeeded", job  # the embedded consumer ran it
        demo = httpx.get(f"{url}/api/v1/jobs", params={"status": "succeeded"}, headers=auth).json()["items"]
        assert [(j["dataset_id"], j["preset"]) for j in demo if j["id"] != job["id"]] == [(1, "smoke")], demo
    finally:
        server.send_signal(signal.SIGINT)
        server.wait(20)
