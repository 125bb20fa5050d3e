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

import httpx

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


def settings_for(env: dict[str, str]):  # noqa: ANN201 - backend.settings.Settings
    """The same settings in this process (to register models beside the server)."""
    from backend.settings import Settings

    return Settings(_env_file=None, **{k.removeprefix("CASOG_").lower(): v for k, v in env.items()
                                       if k.startswith("CASOG_")})


@contextmanager
def running_service(env: dict[str, str], log: Path) -> Iterator[str]:
    """Start ``uvicorn backend.app:create_app`` and yield its base URL once ``/readyz`` answers 200."""
    port = free_port()
    with log.open("wb") as out:
        proc = subprocess.Popen([sys.executable, "-m", "uvicorn", "backend.app:create_app", "--factory",
                                 "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning",
                                 "--no-access-log"], env=env, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                if httpx.get(f"{url}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the service did not start:\n{log.read_text()[-3000:]}")
            time.sleep(0.2)
        yield url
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
