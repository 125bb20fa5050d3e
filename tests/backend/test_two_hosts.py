"""Two hosts that share no disk: ``casog serve`` here and ``casog worker`` in a network namespace of its own
(``ip netns`` with a veth pair, made by the test as root), each with its own empty data folder, sharing only
PostgreSQL, Redis and the object store (moto's S3 server). A job submitted to the API is trained by the
worker over there, and the API serves the model it reads from the store; the delivery's TD errors are
computed over there too. Then that worker is killed (SIGKILL) in the middle of a second job, and a worker
on a third "machine" (another process with another empty data folder) resumes it from the checkpoint in
the store.

The worker reaches the three services at the host's end of the veth pair, through TCP forwarders this test
runs there (PostgreSQL, Redis and moto listen on 127.0.0.1 only). Where namespaces cannot be made (not
root, no ``ip``), the worker is a separate process of this host with its own data folder, and the test
says so in its output."""

from __future__ import annotations

import json
import os
import secrets
import selectors
import shutil
import signal
import socket
import subprocess
import sys
import threading
import uuid
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlparse

import pytest

from backend.storage import open_storage
from tests.backend.conftest import FAKE_POLICY_LOADER, FAKE_TRAINER, REDIS_URL, fresh_pg
from tests.backend.fakes import make_episode, spec_steps, upload
from tests.backend.test_cli import free_port
from tests.backend.test_jobs import done, queue_job, wait
from tests.backend.test_policy import masks, packed
from tests.waiting import wait_until

ROOT = Path(__file__).resolve().parents[2]
_NET = f"10.{200 + os.getpid() % 50}.{uuid.uuid4().int % 250}"  # a /30 of its own: runs beside each other
HOST_IP, WORKER_IP = f"{_NET}.1", f"{_NET}.2"


class Forwarder:
    """TCP from ``listen`` (the host's end of the veth pair) to ``127.0.0.1:port``, one thread."""

    def __init__(self, host: str, ports: list[int]):
        self.sel = selectors.DefaultSelector()
        self.servers = []
        for port in ports:
            s = socket.create_server((host, port))
            s.setblocking(False)
            self.sel.register(s, selectors.EVENT_READ, ("accept", port))
            self.servers.append(s)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            for key, _ in self.sel.select(0.2):
                kind, arg = key.data
                if kind == "accept":
                    conn, _ = key.fileobj.accept()
                    up = socket.create_connection(("127.0.0.1", arg))
                    for a, b in ((conn, up), (up, conn)):
                        a.setblocking(False)
                        self.sel.register(a, selectors.EVENT_READ, ("pipe", b))
                    continue
                try:
                    data = key.fileobj.recv(65536)
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError:
                    data = b""
                if data:
                    arg.setblocking(True)
                    try:
                        arg.sendall(data)
                    except OSError:
                        data = b""
                    arg.setblocking(False)
                if not data:
                    for s in (key.fileobj, arg):
                        try:
                            self.sel.unregister(s)
                        except (KeyError, ValueError):
                            pass
                        s.close()

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        for key in list(self.sel.get_map().values()):
            key.fileobj.close()


def _ip(*args: str) -> bool:
    return subprocess.run(["ip", *args], capture_output=True).returncode == 0


@pytest.fixture
def other_host(s3_endpoint: str) -> Iterator[tuple[list[str], str]]:
    """(the command prefix that runs a process on the other host, the address it reaches our services at)."""
    ns = f"casog-{uuid.uuid4().hex[:6]}"
    host_if, worker_if = f"{ns[-6:]}h", f"{ns[-6:]}w"
    made = shutil.which("ip") and os.geteuid() == 0 and _ip("netns", "add", ns)
    if not made:
        print("two hosts: no network namespace here (not root, or no `ip`); the worker is a separate process")
        yield [], "127.0.0.1"
        return
    try:
        assert _ip("link", "add", host_if, "type", "veth", "peer", "name", worker_if)
        assert _ip("link", "set", worker_if, "netns", ns)
        assert _ip("addr", "add", f"{HOST_IP}/30", "dev", host_if) and _ip("link", "set", host_if, "up")
        assert _ip("netns", "exec", ns, "ip", "addr", "add", f"{WORKER_IP}/30", "dev", worker_if)
        assert _ip("netns", "exec", ns, "ip", "link", "set", worker_if, "up")
        assert _ip("netns", "exec", ns, "ip", "link", "set", "lo", "up")
        ports = [5432, urlparse(REDIS_URL).port or 6379, urlparse(s3_endpoint).port]
        fwd = Forwarder(HOST_IP, ports)
        try:
            print(f"two hosts: the worker runs in network namespace {ns} ({WORKER_IP}), reaching the services at {HOST_IP}")
            yield ["ip", "netns", "exec", ns], HOST_IP
        finally:
            fwd.close()
    finally:
        _ip("link", "del", host_if)
        _ip("netns", "del", ns)


def _env(data_dir: Path, db_url: str, s3_url: str, endpoint: str, queue: str, **more: str) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CASOG_")}
    env.update(PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1", AWS_ENDPOINT_URL=endpoint,
               CASOG_DATA_DIR=str(data_dir), CASOG_DATABASE_URL=db_url, CASOG_QUEUE_NAME=queue, CASOG_STORAGE_URL=s3_url, CASOG_TRAINER_COMMAND=json.dumps(FAKE_TRAINER),
               CASOG_POLICY_LOADER=FAKE_POLICY_LOADER, CASOG_EVAL_SELECTIONS="greedy", CASOG_EVAL_HELD_OUT="false",
               CASOG_EVAL_EPISODES="3", CASOG_DEPLOY_MIN_EPISODES="3", CASOG_HEARTBEAT_INTERVAL_S="0.3",
               CASOG_STORE_SYNC_INTERVAL_S="0", CASOG_ENVIRONMENT="development", FAKE_TRAINER_SLEEP="0.01",
               **more)
    return env


def _stop(proc: subprocess.Popen, log: Path) -> str:
    proc.terminate()
    try:
        proc.wait(20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    return log.read_text(errors="replace")[-3000:]


def test_a_job_submitted_here_is_trained_there_and_served_here(other_host, s3_url: str, s3_endpoint: str,
                                                               pg_template: str, tmp_path: Path) -> None:
    import httpx

    prefix, services_at = other_host
    db_url, drop = fresh_pg(pg_template)
    queue = f"two-hosts-{uuid.uuid4().hex[:8]}"
    api_data, worker_data = tmp_path / "api-host", tmp_path / "worker-host"
    api_data.mkdir()
    worker_data.mkdir()
    port = free_port()
    api_log, worker_log = tmp_path / "serve.log", tmp_path / "worker.log"
    api = subprocess.Popen([sys.executable, "-m", "casog.cli", "serve", "--port", str(port), "--no-viewer",
                            "--log-level", "warning"], cwd=api_data, stdout=api_log.open("wb"), stderr=subprocess.STDOUT,
                           env=_env(api_data, db_url, s3_url, s3_endpoint, queue, CASOG_QUEUE_URL=REDIS_URL,
                                    CASOG_REQUIRE_AUTH="false",
                                    CASOG_VIEWER_SECRET=secrets.token_hex(16)))

    def start_worker(prefix: list[str], data: Path, at: str, log: Path) -> subprocess.Popen:
        """``casog worker`` (run under ``prefix``: in the other namespace) reaching the services at ``at``."""
        data.mkdir(exist_ok=True)
        env = _env(data, db_url.replace("@127.0.0.1:", f"@{at}:"), s3_url, s3_endpoint.replace("127.0.0.1", at),
                   queue, CASOG_QUEUE_URL=REDIS_URL.replace("127.0.0.1", at), CASOG_MIGRATE_ON_START="false")
        env["FAKE_TRAINER_SLEEP"] = "0.05"  # the second job takes seconds: long enough to be killed in
        return subprocess.Popen([*prefix, sys.executable, "-m", "casog.cli", "worker"], cwd=data,
                                stdout=log.open("wb"), stderr=subprocess.STDOUT, env=env)

    worker = start_worker(prefix, worker_data, services_at, worker_log)
    second, second_log = None, tmp_path / "worker-2.log"
    url = f"http://127.0.0.1:{port}"
    try:
        def up() -> bool:
            assert api.poll() is None, api_log.read_text()
            assert worker.poll() is None, worker_log.read_text()
            try:
                return httpx.get(f"{url}/healthz", timeout=1).status_code == 200
            except httpx.HTTPError:
                return False

        wait_until("casog serve to answer", up)
        with httpx.Client(base_url=url, timeout=30) as c:
            upload(c, [make_episode([0, 0, 5], seed=1, name="e1"), make_episode([0, 1, 0, 0], seed=2, name="e2")])
            ds = c.post("/api/v1/datasets", json={"name": "two-hosts"}).json()["id"]
            job = wait(c, queue_job(c, ds, **spec_steps(3))["id"], done)
            assert job["status"] == "succeeded", (job, worker_log.read_text()[-3000:])
            assert job["worker"].split(":")[1] == str(worker.pid)  # trained by the worker over there
            mid = job["model_id"]
            assert c.post("/api/v1/deployments", json={"model_id": mid}).status_code == 201
            sid = c.post("/api/v1/policy/sessions", json={"phantom_id": "default"}).json()["id"]
            v, w = masks()
            for _ in range(3):
                r = c.post(f"/api/v1/policy/sessions/{sid}/act", json=packed(v, w, 0.1))
                assert r.status_code == 200 and r.json()["model_id"] == mid, r.text
            eid = c.post(f"/api/v1/policy/sessions/{sid}/close", json={"outcome": "success"}).json()["episode_id"]

            def td() -> list | None:  # computed by the worker over there (the queue's second task)
                steps = c.get(f"/api/v1/episodes/{eid}", params={"td_model_id": mid}).json()["steps"]
                return steps if steps[0]["td_error"] is not None else None

            assert [s["td_error"] for s in wait_until("the delivery's TD errors", td)] == [0.1, 0.2, None]
        # neither host holds the other's files: the API's folder has the model it loaded from the store
        # (its cache), the worker's the job it trained (its scratch); blobs and job folders are in the store
        api_files = {p.relative_to(api_data).parts[0] for p in api_data.rglob("*") if p.is_file()}
        worker_files = {p.relative_to(worker_data).parts[0] for p in worker_data.rglob("*") if p.is_file()}
        assert "models" in api_files and not api_files & {"blobs", "jobs", "scratch", "journals"}, api_files
        assert "scratch" in worker_files and not worker_files & {"blobs", "jobs", "journals"}, worker_files
        assert (worker_data / "scratch" / "jobs" / f"job-{job['id']}" / "run" / "model.safetensors").is_file()
        assert not (api_data / "scratch").exists()

        # The worker over there is killed (SIGKILL) mid-run; a worker on a third machine, with an empty data
        # folder, takes the job back and resumes it from the checkpoint in the store.
        jobs_store = open_storage(s3_url).sub("jobs")
        with httpx.Client(base_url=url, timeout=30) as c:
            job_id = queue_job(c, ds, **spec_steps(60))["id"]

            def checkpointed() -> int | None:
                try:
                    step = json.loads(jobs_store.get(f"job-{job_id}/run/checkpoint.json"))["step"]
                except FileNotFoundError:
                    return None
                return step if step >= 10 else None

            at = wait_until("a checkpoint of the second job in the store", checkpointed, every=0.05)
            worker.send_signal(signal.SIGKILL)
            worker.wait(10)
            second = start_worker([], tmp_path / "third-host", "127.0.0.1", second_log)
            job = wait(c, job_id, done)
            assert job["status"] == "succeeded" and job["attempts"] == 2, (job, second_log.read_text()[-3000:])
            assert job["worker"].split(":")[1] == str(second.pid)
            assert [m["step"] for m in job["metrics"]] == list(range(1, 61))
        runs = [json.loads(ln) for ln in jobs_store.get(f"job-{job_id}/run/invocations.jsonl").decode().splitlines()]
        assert [r["resume"] for r in runs] == [False, True] and runs[1]["pid"] != runs[0]["pid"]
        assert at >= 10 and not (tmp_path / "third-host" / "blobs").exists()
    finally:
        api_out, worker_out = _stop(api, api_log), _stop(worker, worker_log)
        second_out = _stop(second, second_log) if second is not None else ""
        drop()
    assert "Traceback" not in worker_out, worker_out
    assert "Traceback" not in second_out, second_out
    assert "Traceback" not in api_out, api_out
