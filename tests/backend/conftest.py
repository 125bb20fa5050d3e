"""Fixtures for the service tests: every test gets a fresh database on SQLite and on PostgreSQL.

PostgreSQL (127.0.0.1:5432) and Redis (127.0.0.1:6379) must be running (``.ci/run`` starts them); a test
that needs one fails with a clear message when it is down — it never skips silently.
"""

from __future__ import annotations

import os
import shutil
import sys
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

from backend.runtime import Runtime
from backend.settings import Settings

PG_ADMIN_URL = os.environ.get("CASOG_TEST_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres")
REDIS_URL = os.environ.get("CASOG_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")
HERE = Path(__file__).resolve().parent
FAKE_TRAINER = [sys.executable, str(HERE / "fake_trainer.py")]
FAKE_POLICY_LOADER = "tests.backend.fakes:load_policy"


def _pg_admin():
    engine = create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")
    try:
        with engine.connect() as c:
            c.execute(text("SELECT 1"))
    except Exception as e:  # noqa: BLE001
        pytest.fail(f"PostgreSQL is not reachable at {PG_ADMIN_URL} ({type(e).__name__}: {e}); "
                    "start it (.ci/run does) — these tests do not skip", pytrace=False)
    return engine


@pytest.fixture(scope="session")
def pg_template() -> Iterator[str]:
    """A migrated template database; each test copies it (CREATE DATABASE ... TEMPLATE)."""
    from backend import migrate
    from backend.db import make_engine

    admin = _pg_admin()
    name = f"casog_tmpl_{os.getpid()}"
    with admin.connect() as c:
        c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        c.execute(text(f'CREATE DATABASE "{name}"'))
    url = make_url(PG_ADMIN_URL).set(database=name).render_as_string(hide_password=False)
    engine = make_engine(url)
    migrate.upgrade(engine)
    engine.dispose()
    yield name
    with admin.connect() as c:
        c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
    admin.dispose()


@pytest.fixture(scope="session")
def sqlite_template(tmp_path_factory) -> Path:
    from backend import migrate
    from backend.db import make_engine

    path = tmp_path_factory.mktemp("tmpl") / "template.db"
    engine = make_engine(f"sqlite:///{path}")
    migrate.upgrade(engine)
    engine.dispose()
    return path


def fresh_pg(pg_template: str | None = None) -> tuple[str, callable]:
    """A new empty (or template-copied) database; returns its URL and a function that drops it."""
    admin = _pg_admin()
    name = f"casog_t_{uuid.uuid4().hex[:12]}"
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}"' + (f' TEMPLATE "{pg_template}"' if pg_template else "")))

    def drop() -> None:
        with admin.connect() as c:
            c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()

    return make_url(PG_ADMIN_URL).set(database=name).render_as_string(hide_password=False), drop


@pytest.fixture(params=["sqlite", "postgresql"])
def engine_kind(request) -> str:
    return request.param


@pytest.fixture
def db_url(engine_kind: str, tmp_path: Path, request) -> Iterator[str]:
    """A fresh, migrated database of this test's engine, dropped afterwards."""
    if engine_kind == "sqlite":
        path = tmp_path / "casog.db"
        shutil.copy(request.getfixturevalue("sqlite_template"), path)
        yield f"sqlite:///{path}"
        return
    url, drop = fresh_pg(request.getfixturevalue("pg_template"))
    yield url
    drop()


TEST_HOST = "testserver"
"""The name TestClient puts in ``Host``; the service answers only to the names it is told."""


def make_settings(db_url: str, tmp_path: Path, **overrides) -> Settings:
    """Settings of a test service. Authentication is OFF, explicitly, on the loopback default host: the tests
    that are not about authentication send no token; those that are pass ``require_auth=True`` (and a token)."""
    values = dict(database_url=db_url, data_dir=tmp_path / "data", environment="development",
                  require_auth=False, allowed_hosts=[TEST_HOST],
                  embedded_worker=False, trainer_command=FAKE_TRAINER, policy_loader=FAKE_POLICY_LOADER,
                  heartbeat_interval_s=0.2, stale_after_s=30.0, eval_episodes=3, max_upload_bytes=4_000_000,
                  max_episode_bytes=1_000_000, _env_file=None)
    values.update(overrides)
    return Settings(**values)


@pytest.fixture
def settings(db_url: str, tmp_path: Path) -> Settings:
    return make_settings(db_url, tmp_path)


@pytest.fixture
def runtime(settings: Settings) -> Iterator[Runtime]:
    rt = Runtime(settings)
    yield rt
    rt.close()


@pytest.fixture
def client(runtime: Runtime):
    from fastapi.testclient import TestClient

    from backend.app import create_app

    with TestClient(create_app(runtime=runtime)) as c:
        yield c


@pytest.fixture
def redis_url() -> str:
    import redis

    try:
        redis.Redis.from_url(REDIS_URL).ping()
    except Exception as e:  # noqa: BLE001
        pytest.fail(f"Redis is not reachable at {REDIS_URL} ({type(e).__name__}: {e}); "
                    "start it (.ci/run does) — these tests do not skip", pytrace=False)
    return REDIS_URL


@pytest.fixture
def proxied_viewer(runtime: Runtime, tmp_path: Path) -> Iterator[tuple[str, object]]:
    """(``host:port`` of the service, the viewer): the service (uvicorn, a real port) in a thread, proxying
    to a viewer of ``runtime`` started on a free port."""
    import socket
    import threading
    import time

    import uvicorn

    from backend.app import create_app
    from backend.viewer.app import ReplayViewer

    viewer = ReplayViewer(runtime, "127.0.0.1", 0)
    api_rt = Runtime(make_settings(runtime.settings.database_url, tmp_path,
                                   viewer_upstream=f"http://127.0.0.1:{viewer.port}"))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(create_app(runtime=api_rt), host="127.0.0.1", port=port,
                                           log_level="warning", lifespan="on"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    while not server.started and thread.is_alive():
        time.sleep(0.05)
    try:
        yield f"127.0.0.1:{port}", viewer
    finally:
        server.should_exit = True
        thread.join(30)
        viewer.stop()
        api_rt.close()


# ---- the object store: moto's S3 server on 127.0.0.1, one for the session, a fresh bucket per test ----

S3_ENV = {"AWS_ACCESS_KEY_ID": "casog-test", "AWS_SECRET_ACCESS_KEY": "casog-test-secret",
          "AWS_REGION": "us-east-1", "AWS_ALLOW_HTTP": "true"}


@pytest.fixture(scope="session")
def s3_endpoint() -> Iterator[str]:
    """``http://127.0.0.1:PORT`` of moto's S3 server; the AWS_* variables point every client (and every
    process the tests start) at it."""
    import logging

    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.ERROR)  # one line per request otherwise
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    endpoint = f"http://{host}:{port}"
    saved = {k: os.environ.get(k) for k in [*S3_ENV, "AWS_ENDPOINT_URL"]}
    os.environ.update(S3_ENV, AWS_ENDPOINT_URL=endpoint)
    yield endpoint
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
    server.stop()


@pytest.fixture
def s3_url(s3_endpoint: str) -> str:
    """``s3://<fresh bucket>/casog``: an empty object store for this test."""
    import boto3

    bucket = f"casog-{uuid.uuid4().hex[:12]}"
    boto3.client("s3", endpoint_url=s3_endpoint, region_name=S3_ENV["AWS_REGION"]).create_bucket(Bucket=bucket)
    return f"s3://{bucket}/casog"


@pytest.fixture(params=["local", "s3"])
def storage_kind(request) -> str:
    return request.param


@pytest.fixture
def storage_url(storage_kind: str, tmp_path: Path, request) -> str:
    """The storage of this test's kind: a folder of its own, or a fresh bucket."""
    if storage_kind == "local":
        return (tmp_path / "store").resolve().as_uri()
    return request.getfixturevalue("s3_url")
