"""A real ``casog`` service for the benchmarks: uvicorn in a subprocess on a free port, SQLite, its own
data folder; the benchmark talks to it over HTTP like a bridge or ``casog upload`` would."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

import httpx

if TYPE_CHECKING:
    from backend.settings import Settings

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def service_env(data_dir: Path, **values: str) -> dict[str, str]:
    """CASOG_* settings of a development service on SQLite in ``data_dir``, no job consumer."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("CASOG_")}
    env.update({"PYTHONPATH": str(ROOT), "CASOG_DATA_DIR": str(data_dir),
                "CASOG_DATABASE_URL": f"sqlite:///{data_dir / 'casog.db'}", "CASOG_EMBEDDED_WORKER": "false",
                "CASOG_REQUIRE_AUTH": "false"})  # off explicitly: the service binds 127.0.0.1
    env.update({f"CASOG_{k.upper()}": str(v) for k, v in values.items()})
    return env


def settings_for(env: dict[str, str]) -> Settings:
    """The same settings in this process (to register models beside the server)."""
    from backend.settings import Settings

    return Settings(_env_file=None, **{k.removeprefix("CASOG_").lower(): v for k, v in env.items()
                                       if k.startswith("CASOG_")})


@contextmanager
def running_service(env: dict[str, str], log: Path) -> Iterator[str]:
    """Start ``uvicorn backend.app:create_app`` and yield its base URL once ``/readyz`` answers 200."""
    with running_process(env, log) as (url, _):
        yield url


@contextmanager
def running_process(env: dict[str, str], log: Path, root: Path = ROOT) -> Iterator[tuple[str, subprocess.Popen]]:
    """:func:`running_service` that also yields the server process, running the code of ``root`` (another
    checkout, e.g. a ``git worktree`` of an older commit, to measure before and after)."""
    port = free_port()
    env = {**env, "PYTHONPATH": str(root)}
    with log.open("wb") as out:
        proc = subprocess.Popen([sys.executable, "-m", "uvicorn", "backend.app:create_app", "--factory",
                                 "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning",
                                 "--no-access-log"], env=env, cwd=root, stdout=out, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 300  # a busy shared machine starts a service slowly
        while True:
            try:
                if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the service did not start:\n{log.read_text()[-3000:]}")
            time.sleep(0.2)
        yield url, proc
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def percentile(values: list[float], q: float) -> float:
    import numpy as np

    return float(np.percentile(np.asarray(values), q))


_REGISTER = """
import json, sys
from pathlib import Path
from backend import migrate
from backend.runtime import Runtime
from backend.services import registry
from backend.settings import Settings
run, fake = Path(sys.argv[1]), json.loads(sys.argv[2])
run.mkdir(parents=True, exist_ok=True)
(run / "model.safetensors").write_bytes(b"fake weights " + run.name.encode())
(run / "config.json").write_text(json.dumps({"image_shape": [140, 140], "fake": fake}))
rt = Runtime(Settings(_env_file=None))
migrate.upgrade(rt.engine)
with rt.sessions() as db:
    m = registry.register(db, rt.blobs, rt.journal, run, name="fake", algorithm="casog", job_id=None,
                          dataset_id=None, metrics={}, training_hours=None)
    print(m.id)
rt.close()
"""

FAKE_POLICY_LOADER = "tests.backend.fakes:load_policy"
"""The tests' policy (``tests/backend/fakes.py``): a fixed action after ``sleep`` seconds, no network."""


def register_fake_model(env: dict[str, str], run_dir: Path, root: Path = ROOT, **fake: object) -> int:
    """Migrate the service's database and register a model of the tests' fake policy (``fake``: its
    ``action``, ``sleep``), with the code of ``root``, before the service starts; returns its id. Serve it
    with ``CASOG_POLICY_LOADER`` = :data:`FAKE_POLICY_LOADER`, deploy it over HTTP."""
    import json

    out = subprocess.run([sys.executable, "-c", _REGISTER, str(run_dir), json.dumps(fake)], cwd=root,
                         env={**env, "PYTHONPATH": str(root)}, capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(f"registering the fake model failed:\n{out.stderr[-3000:]}")
    return int(out.stdout.strip().splitlines()[-1])
