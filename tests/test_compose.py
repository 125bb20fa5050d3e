"""docker-compose.yml: the compose CLI accepts it, and what it wires matches the service's settings.

There is no Docker engine on our machines, so the stack is not started here (MinIO included: the object
store is tested against moto's S3 server, tests/backend/test_object_store.py and test_two_hosts.py); the compose CLI's own
``config`` (v2 ``docker compose`` where installed, else Debian's ``docker-compose`` v1, which ``.ci/run``
installs) parses, validates and interpolates the file.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from backend.settings import Settings

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "t" * 40
MINIO_PASSWORD = "m" * 16


def compose_cli() -> list[str]:
    docker = shutil.which("docker")
    if docker and subprocess.run([docker, "compose", "version"], capture_output=True).returncode == 0:
        return [docker, "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    pytest.fail("no compose CLI: install Debian's docker-compose (.ci/run does)", pytrace=False)


def config(env: dict[str, str]) -> subprocess.CompletedProcess:
    clean = {k: v for k, v in os.environ.items() if not k.startswith(("CASOG_", "POSTGRES_", "MINIO_", "AWS_"))}
    return subprocess.run([*compose_cli(), "-f", str(ROOT / "docker-compose.yml"), "config"],
                          capture_output=True, text=True, env={**clean, **env}, cwd=ROOT)


@pytest.fixture(scope="module")
def resolved() -> dict:
    out = config({"CASOG_ADMIN_TOKEN": TOKEN, "MINIO_ROOT_PASSWORD": MINIO_PASSWORD})
    assert out.returncode == 0, out.stderr
    return yaml.safe_load(out.stdout)


ONE_SHOT = {"minio-bucket"}
"""Services that run once and exit (the bucket is made): no health check to keep."""


def test_compose_config_validates_and_wires_the_platform(resolved: dict) -> None:
    services = resolved["services"]
    assert set(services) == {"postgres", "redis", "minio", "minio-bucket", "api", "worker", "viewer"}
    for name, svc in services.items():
        assert name in ONE_SHOT or "healthcheck" in svc, f"{name} has no health check"
    # Workers scale: nothing pins one container (no fixed name, no published port).
    assert "container_name" not in services["worker"] and "ports" not in services["worker"]
    # The viewer has no authentication of its own: it must not be published, only proxied by the API.
    assert "ports" not in services["viewer"]
    assert services["api"]["depends_on"]["postgres"]["condition"] == "service_healthy"
    assert services["api"]["depends_on"]["minio-bucket"]["condition"] == "service_completed_successfully"
    assert services["worker"]["depends_on"]["api"]["condition"] == "service_healthy"
    mounted: dict[str, str] = {}
    for name in ("api", "worker", "viewer"):
        env = services[name]["environment"]
        assert env["CASOG_ADMIN_TOKEN"] == TOKEN
        assert env["CASOG_QUEUE_URL"] == "redis://redis:6379/0"
        assert env["CASOG_DATABASE_URL"].startswith("postgresql+psycopg://casog:casog@postgres:5432/")
        # what they share is the object store, not a disk
        assert env["CASOG_STORAGE_URL"] == "s3://casog/casog" and env["AWS_ENDPOINT_URL"] == "http://minio:9000"
        assert env["AWS_SECRET_ACCESS_KEY"] == MINIO_PASSWORD
        for v in services[name].get("volumes", []):
            source = v["source"] if isinstance(v, dict) else v.split(":")[0]
            assert source not in mounted, f"{name} and {mounted.get(source)} share the volume {source}"
            mounted[source] = name
    assert "volumes" not in services["worker"], "a worker mounts a volume: it must need none"
    assert services["minio"]["environment"]["MINIO_ROOT_PASSWORD"] == MINIO_PASSWORD
    assert {"pgdata", "redisdata", "miniodata"} <= set(resolved["volumes"])
    assert "casog-data" not in resolved["volumes"]


def test_every_casog_variable_is_a_setting_and_the_production_settings_are_accepted(resolved: dict) -> None:
    env = resolved["services"]["api"]["environment"]
    fields = {f"CASOG_{name.upper()}" for name in Settings.model_fields}
    unknown = sorted(k for k in env if k.startswith("CASOG_") and k not in fields)
    assert not unknown, f"compose sets variables the service does not read: {unknown}"
    values = {k.removeprefix("CASOG_").lower(): (json.loads(v) if v in ("true", "false") else v)
              for k, v in env.items() if k.startswith("CASOG_")}
    s = Settings(_env_file=None, **values)  # the production validator refuses unsafe settings
    assert s.environment == "production" and s.require_auth and s.queue_url.startswith("redis://")


def test_compose_refuses_to_start_without_an_admin_token() -> None:
    out = config({"MINIO_ROOT_PASSWORD": MINIO_PASSWORD})
    assert out.returncode != 0
    assert "CASOG_ADMIN_TOKEN" in out.stderr


def test_compose_refuses_to_start_without_an_object_store_password() -> None:
    out = config({"CASOG_ADMIN_TOKEN": TOKEN})
    assert out.returncode != 0
    assert "MINIO_ROOT_PASSWORD" in out.stderr
