"""Settings, authentication, health, OpenAPI."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from backend.runtime import Runtime
from backend.settings import Settings
from tests.backend.conftest import make_settings


def test_settings_refuse_unsafe_defaults_outside_development() -> None:
    Settings(_env_file=None)  # development: anything goes
    with pytest.raises(ValidationError, match="CASOG_REQUIRE_AUTH"):
        Settings(environment="production", database_url="postgresql+psycopg://db/casog", _env_file=None)
    with pytest.raises(ValidationError, match="CASOG_DATABASE_URL"):
        Settings(environment="production", require_auth=True, _env_file=None)
    with pytest.raises(ValidationError, match="at least 32"):
        Settings(environment="test", require_auth=True, admin_token="short", _env_file=None)
    ok = Settings(environment="production", require_auth=True, admin_token="x" * 40,
                  database_url="postgresql+psycopg://db/casog", _env_file=None)
    assert ok.require_auth


def test_settings_from_environment(monkeypatch) -> None:  # noqa: ANN001
    monkeypatch.setenv("CASOG_DATABASE_URL", "postgresql+psycopg://u@h/d")
    monkeypatch.setenv("CASOG_QUEUE_URL", "redis://127.0.0.1:6379/0")
    monkeypatch.setenv("CASOG_TRAINER_COMMAND", '["python", "t.py"]')
    s = Settings(_env_file=None)
    assert (s.database_url, s.queue_url, s.trainer_command) == ("postgresql+psycopg://u@h/d",
                                                                "redis://127.0.0.1:6379/0", ["python", "t.py"])


def test_tokens_required_when_auth_is_on(db_url: str, tmp_path: Path) -> None:
    from fastapi.testclient import TestClient

    from backend.app import create_app

    admin = "a" * 40
    rt = Runtime(make_settings(db_url, tmp_path, environment="test", require_auth=True, admin_token=admin))
    try:
        with TestClient(create_app(runtime=rt)) as c:
            assert c.get("/healthz").status_code == 200  # probes need no token
            r = c.get("/api/v1/episodes")
            assert r.status_code == 401 and r.json()["error"]["code"] == "unauthorized"
            assert c.get("/api/v1/episodes", headers={"Authorization": "Bearer wrong"}).status_code == 401
            made = c.post("/api/v1/tokens", json={"name": "bridge"}, headers={"Authorization": f"Bearer {admin}"})
            assert made.status_code == 201
            tok = made.json()["token"]
            assert c.get("/api/v1/episodes", headers={"Authorization": f"Bearer {tok}"}).status_code == 200
            listed = c.get("/api/v1/tokens", headers={"Authorization": f"Bearer {tok}"}).json()
            assert all(t["token"] is None for t in listed) and {t["name"] for t in listed} == {"admin", "bridge"}
            with rt.sessions() as db:
                from sqlalchemy import select

                from backend import models

                hashes = list(db.scalars(select(models.ApiToken.token_hash)))
            assert tok not in hashes and admin not in hashes  # stored hashed
            c.delete(f"/api/v1/tokens/{made.json()['id']}", headers={"Authorization": f"Bearer {admin}"})
            assert c.get("/api/v1/episodes", headers={"Authorization": f"Bearer {tok}"}).status_code == 401
    finally:
        rt.close()


def test_readyz_reports_an_unreachable_queue(db_url: str, tmp_path: Path) -> None:
    from fastapi.testclient import TestClient

    from backend.app import create_app

    rt = Runtime(make_settings(db_url, tmp_path, queue_url="redis://127.0.0.1:1/0"))
    try:
        with TestClient(create_app(runtime=rt)) as c:
            r = c.get("/readyz")
            assert r.status_code == 503 and r.json()["checks"]["queue"].startswith("error")
            assert r.json()["checks"]["database"] == "ok"
    finally:
        rt.close()


def test_openapi_has_examples(client) -> None:  # noqa: ANN001
    spec = client.get("/openapi.json").json()
    assert "/api/v1/sessions" in spec["paths"] and "/api/v1/policy/sessions/{session_id}/act" in spec["paths"]
    act = spec["paths"]["/api/v1/policy/sessions/{session_id}/act"]["post"]["requestBody"]["content"]
    assert {"image/png", "image/jpeg", "application/json"} <= set(act)
    assert spec["components"]["schemas"]["JobCreate"]["examples"]
    assert "multipart/form-data" in spec["paths"]["/api/v1/sessions"]["post"]["requestBody"]["content"]
