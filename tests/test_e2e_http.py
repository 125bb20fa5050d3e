"""End to end over real HTTP, every piece in its own process as deployed: ``casog serve`` (SQLite,
embedded queue consumer, the real trainer, authentication on) ← ``casog upload`` of the synthetic
42-episode dataset → dataset → smoke-preset training job → deployment → ``casog bridge --n 3`` in the
simulator → the three deliveries listed for review, each with the deployed model's TD errors.

About a minute on 2 CPU cores (training, evaluation and each TD run start a torch process)."""

from __future__ import annotations

import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

httpx = pytest.importorskip("httpx")

from tests.waiting import HANG_BOUND_S, wait_until  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "casog.cli"]
N_DELIVERIES = 3
MAX_STEPS = 40


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]




@pytest.fixture
def server(tmp_path: Path) -> Iterator[tuple[str, str, dict]]:
    """``casog serve`` on a free port; yields (url, admin token, env); killed at the end."""
    port, admin = free_port(), secrets.token_hex(24)
    env = {k: v for k, v in os.environ.items() if not k.startswith("CASOG_")}
    env.update(CASOG_DATABASE_URL=f"sqlite:///{tmp_path / 'casog.db'}", CASOG_DATA_DIR=str(tmp_path / "data"),
               CASOG_ENVIRONMENT="development", CASOG_REQUIRE_AUTH="true", CASOG_ADMIN_TOKEN=admin,
               CASOG_EVAL_EPISODES="3", CASOG_HEARTBEAT_INTERVAL_S="0.5", PYTHONUNBUFFERED="1",
               CASOG_VIEWER_PORT=str(free_port()))  # the whole platform, replay viewer included
    log = (tmp_path / "serve.log").open("wb")
    proc = subprocess.Popen([*CLI, "serve", "--port", str(port), "--log-level", "warning"], cwd=ROOT, env=env,
                            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    url = f"http://127.0.0.1:{port}"

    def up() -> bool:
        if proc.poll() is not None:
            raise AssertionError(f"casog serve exited {proc.returncode}:\n{(tmp_path / 'serve.log').read_text()}")
        try:
            return httpx.get(f"{url}/healthz", timeout=1).status_code == 200
        except httpx.HTTPError:
            return False

    try:
        wait_until("casog serve to answer /healthz", up, every=0.3)
        yield url, admin, env
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)  # uvicorn's graceful stop; the consumer kills its trainer
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        log.close()


def run_cli(args: list[str], env: dict) -> subprocess.CompletedProcess:
    """``casog ARGS``, bounded only against a hang (tests/waiting.py)."""
    r = subprocess.run([*CLI, *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=HANG_BOUND_S)
    assert r.returncode == 0, f"casog {' '.join(args)} exited {r.returncode}:\n{r.stdout}\n{r.stderr}"
    return r


def test_upload_train_deploy_bridge_review(server, tmp_path: Path) -> None:
    url, admin, env = server
    started = time.monotonic()
    api = httpx.Client(base_url=f"{url}/api/v1", headers={"Authorization": f"Bearer {admin}"}, timeout=30)

    data = tmp_path / "demos"
    run_cli(["dataset", "generate", "--out", str(data), "--seed", "0"], env)
    run_cli(["upload", str(data), "--url", url, "--token", admin], env)
    assert api.get("/episodes", params={"limit": 1}).json()["total"] == 42

    ds = api.post("/datasets", json={"name": "volunteers", "filter": {}})
    assert ds.status_code == 201, ds.text
    job = api.post("/jobs", json={"algorithm": "casog", "dataset_id": ds.json()["id"], "preset": "smoke"})
    assert job.status_code == 202, job.text
    job_id = job.json()["id"]
    job = wait_until("the smoke job", lambda: (j := api.get(f"/jobs/{job_id}").json())["status"]
                     not in ("queued", "running") and j, every=0.5)
    assert job["status"] == "succeeded" and job["error"] is None, job
    model_id = job["model_id"]
    # a smoke model's evaluation is too small for the deployment gate: deployed by override (recorded)
    assert api.post("/deployments", json={"model_id": model_id}).status_code == 409
    assert api.post("/deployments", json={"model_id": model_id,
                                          "override_reason": "end-to-end test"}).status_code == 201

    robot_token = api.post("/tokens", json={"name": "bridge", "scopes": ["robot"]}).json()["token"]
    bridge = run_cli(["bridge", "--url", url, "--token", robot_token, "--n", str(N_DELIVERIES), "--seed", "0",
                      "--max-steps", str(MAX_STEPS), "--quiet"], env)
    assert f"{N_DELIVERIES} deliveries:" in bridge.stdout, bridge.stdout

    listed = api.get("/episodes", params={"kind": "autonomous"}).json()
    assert listed["total"] == N_DELIVERIES, listed
    for item in listed["items"]:
        assert item["phantom_id"] == "default" and item["outcome"] in ("success", "torque", "exit", "truncated")

        def td_stored(eid: int = item["id"]) -> list | None:
            steps = api.get(f"/episodes/{eid}", params={"td_model_id": model_id}).json()["steps"]
            return steps if all(s["td_error"] is not None for s in steps[:-1]) else None

        steps = wait_until(f"the TD errors of episode {item['id']}", td_stored, every=0.5)
        assert 2 <= len(steps) <= MAX_STEPS + 1 and steps[-1]["td_error"] is None
        assert all(s["td_error"] >= 0 for s in steps[:-1])
        ep = api.get(f"/episodes/{item['id']}").json()
        assert ep["meta"]["rewards"] == "tip track" and ep["meta"]["model_ids"] == [model_id]
        assert ep["meta"]["operator_id"] == f"policy-model-{model_id}"
    print(bridge.stdout.strip(), f"\nend to end: {time.monotonic() - started:.1f} s")  # shown with pytest -s
