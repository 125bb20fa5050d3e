"""Settings, authentication, health, OpenAPI."""

from __future__ import annotations

import typing
from pathlib import Path

import pytest
from pydantic import ValidationError

from backend.runtime import Runtime
from backend.settings import Settings
from tests.backend.conftest import make_settings


def test_settings_refuse_unsafe_defaults_outside_development() -> None:
    Settings(_env_file=None, require_auth=False)  # development on loopback: auth may be off
    with pytest.raises(ValidationError, match="CASOG_REQUIRE_AUTH"):
        Settings(environment="production", require_auth=False, database_url="postgresql+psycopg://db/casog",
                 _env_file=None)
    with pytest.raises(ValidationError, match="CASOG_DATABASE_URL"):
        Settings(environment="production", require_auth=True, _env_file=None)
    with pytest.raises(ValidationError, match="at least 32"):
        Settings(environment="test", require_auth=True, admin_token="short", _env_file=None)
    ok = Settings(environment="production", require_auth=True, admin_token="x" * 40,
                  database_url="postgresql+psycopg://db/casog", _env_file=None)
    assert ok.require_auth


def test_settings_from_environment(monkeypatch) -> None:
    monkeypatch.setenv("CASOG_DATABASE_URL", "postgresql+psycopg://u@h/d")
    monkeypatch.setenv("CASOG_QUEUE_URL", "redis://127.0.0.1:6379/0")
    monkeypatch.setenv("CASOG_TRAINER_COMMAND", '["python", "t.py"]')
    s = Settings(_env_file=None)
    assert (s.database_url, s.queue_url, s.trainer_command) == ("postgresql+psycopg://u@h/d",
                                                                "redis://127.0.0.1:6379/0", ["python", "t.py"])


ADMIN = "a" * 40


@pytest.fixture
def auth_client(db_url: str, tmp_path: Path):
    """A service that requires tokens, with ``CASOG_ADMIN_TOKEN`` = ADMIN; yields (client, runtime)."""
    from fastapi.testclient import TestClient

    from backend.app import create_app

    rt = Runtime(make_settings(db_url, tmp_path, environment="test", require_auth=True, admin_token=ADMIN))
    try:
        with TestClient(create_app(runtime=rt)) as c:
            yield c, rt
    finally:
        rt.close()


def bearer(token: str) -> dict:
    return {"Authorization": f"Bearer {token}"}


def make_token(c, *scopes: str) -> str:
    r = c.post("/api/v1/tokens", json={"name": "-".join(scopes) or "t", "scopes": list(scopes)}, headers=bearer(ADMIN))
    assert r.status_code == 201, r.text
    assert r.json()["scopes"] == sorted(scopes)
    return r.json()["token"]


def test_tokens_required_when_auth_is_on(auth_client) -> None:
    c, rt = auth_client
    assert c.get("/healthz").status_code == 200  # probes need no token
    r = c.get("/api/v1/episodes")
    assert r.status_code == 401 and r.json()["error"]["code"] == "unauthorized"
    assert c.get("/api/v1/episodes", headers=bearer("wrong")).status_code == 401
    made = c.post("/api/v1/tokens", json={"name": "reader"}, headers=bearer(ADMIN))
    assert made.status_code == 201 and made.json()["scopes"] == ["read"]  # the default
    tok = made.json()["token"]
    assert c.get("/api/v1/episodes", headers=bearer(tok)).status_code == 200
    listed = c.get("/api/v1/tokens", headers=bearer(ADMIN)).json()
    assert all(t["token"] is None for t in listed) and {t["name"] for t in listed} == {"admin", "reader"}
    assert {t["name"]: t["scopes"] for t in listed}["admin"] == ["admin"]
    with rt.sessions() as db:
        from sqlalchemy import select

        from backend import models

        hashes = list(db.scalars(select(models.ApiToken.token_hash)))
    assert tok not in hashes and ADMIN not in hashes  # stored hashed
    c.delete(f"/api/v1/tokens/{made.json()['id']}", headers=bearer(ADMIN))
    assert c.get("/api/v1/episodes", headers=bearer(tok)).status_code == 401
    bad = c.post("/api/v1/tokens", json={"name": "x", "scopes": ["root"]}, headers=bearer(ADMIN))
    assert bad.status_code == 422 and bad.json()["error"]["field"].startswith("body.scopes")


# (method, path, json body, the scope it needs): one representative request per scope and resource
GUARDED = [
    ("GET", "/api/v1/episodes", None, "read"),
    ("GET", "/api/v1/sessions", None, "read"),
    ("GET", "/api/v1/operators/stats", None, "read"),
    ("GET", "/api/v1/datasets", None, "read"),
    ("GET", "/api/v1/jobs", None, "read"),
    ("GET", "/api/v1/models", None, "read"),
    ("GET", "/api/v1/deployments/current", None, "read"),
    ("GET", "/api/v1/phantoms", None, "read"),
    ("POST", "/api/v1/sessions", None, "upload"),
    ("POST", "/api/v1/phantoms", {"definition": {}}, "upload"),
    ("PATCH", "/api/v1/episodes/1", {"notes": "x"}, "upload"),
    ("POST", "/api/v1/datasets", {"name": "d"}, "train"),
    ("DELETE", "/api/v1/datasets/1", None, "train"),
    ("POST", "/api/v1/jobs", {"dataset_id": 1}, "train"),
    ("POST", "/api/v1/jobs/1/cancel", None, "train"),
    ("POST", "/api/v1/deployments", {"model_id": 1}, "deploy"),
    ("POST", "/api/v1/policy/sessions", {}, "robot"),
    ("POST", "/api/v1/policy/sessions/x/act", {}, "robot"),
    ("POST", "/api/v1/policy/sessions/x/close", {}, "robot"),
    ("GET", "/api/v1/tokens", None, "admin"),
    ("POST", "/api/v1/tokens", {"name": "n"}, "admin"),
]


def test_each_route_needs_its_scope(auth_client) -> None:
    """401 without a token, 403 with a token lacking the scope, past the check (any other status) with it."""
    c, _ = auth_client
    by_scope = {s: make_token(c, s) for s in ("read", "upload", "train", "deploy", "robot")}
    for method, path, body, scope in GUARDED:
        assert c.request(method, path, json=body).status_code == 401, (method, path)
        for held, tok in by_scope.items():
            r = c.request(method, path, json=body, headers=bearer(tok))
            if held == scope:
                assert r.status_code not in (401, 403), (method, path, held, r.text)
            else:
                assert r.status_code == 403, (method, path, held, r.status_code)
                err = r.json()["error"]
                assert err["code"] == "forbidden" and repr(scope) in err["message"], err
        assert c.request(method, path, json=body, headers=bearer(ADMIN)).status_code not in (401, 403)
    both = make_token(c, "read", "upload")
    assert c.get("/api/v1/episodes", headers=bearer(both)).status_code == 200
    assert c.patch("/api/v1/episodes/1", json={"notes": "x"}, headers=bearer(both)).status_code == 404


OPEN_TO_ANY_TOKEN = {("/api/v1/auth/whoami", "GET"), ("/api/v1/auth/sign-out-everywhere", "POST"),
                     ("/api/v1/auth/sign-out", "POST"),
                     ("/api/v1/auth/redeem", "POST")}
"""Routes that need no scope: the sign-in check and signing oneself out everywhere (any valid token, when auth
is on), and redeeming a sign-in link (no token: the link is the credential, ``tests/backend/test_people.py``)."""


def test_every_api_route_declares_one_scope() -> None:
    """A route added without a scope would be open to every token: refuse that here, for every route
    the app serves under /api/v1 (whichever router it comes from)."""
    import importlib
    import pkgutil

    from fastapi import APIRouter
    from fastapi.routing import APIRoute

    import backend.api.routes as routes_pkg
    from backend.api.deps import Scope
    from backend.app import create_app
    from backend.schemas.tokens import Scope as ScopeLiteral
    from backend.services.tokens import SCOPES

    assert set(typing.get_args(ScopeLiteral)) == set(SCOPES)
    modules = [importlib.import_module(f"{routes_pkg.__name__}.{m.name}") for m in pkgutil.iter_modules(routes_pkg.__path__)
               if m.name != "health"]  # the probes live outside /api/v1 and need no token
    routers = {id(r): r for m in modules for r in vars(m).values() if isinstance(r, APIRouter)}.values()
    api = [r for router in routers for r in router.routes if isinstance(r, APIRoute)]
    spec = create_app(Settings(_env_file=None)).openapi()  # the app serves exactly these routers' routes
    served = {(path, op.upper()) for path, ops in spec["paths"].items() if path.startswith("/api/v1") for op in ops}
    assert len(served) > 30
    assert len(served) == sum(len(r.methods) for r in api if r.include_in_schema)
    for route in api:
        scopes = [d.dependency.scope for d in route.dependencies if isinstance(d.dependency, Scope)]
        if {("/api/v1" + route.path, m) for m in route.methods} <= OPEN_TO_ANY_TOKEN:
            assert scopes == [], route.path
            continue
        assert len(scopes) == 1, (route.path, route.methods, scopes)


def test_whoami_names_the_token_and_its_scopes(auth_client) -> None:
    c, _ = auth_client
    assert c.get("/api/v1/auth/whoami").status_code == 401
    assert c.get("/api/v1/auth/whoami", headers=bearer("casog_not-a-token")).status_code == 401
    tok = make_token(c, "read", "upload")
    r = c.get("/api/v1/auth/whoami", headers=bearer(tok))
    assert r.status_code == 200
    who = r.json()
    assert {k: who[k] for k in ("name", "scopes", "auth_required", "person_id", "role", "kind")} == {
        "name": "read-upload", "scopes": ["read", "upload"], "auth_required": True, "person_id": None, "role": None,
        "kind": "token"}  # a token of no person: its own name


def test_whoami_without_auth_is_an_anonymous_caller_who_may_do_everything(client) -> None:
    from backend.services.tokens import SCOPES

    r = client.get("/api/v1/auth/whoami")
    assert r.status_code == 200
    assert r.json() == {"name": "anonymous", "scopes": sorted(SCOPES), "auth_required": False, "person_id": None,
                        "role": None, "token_id": None, "kind": None}


def test_pages_are_served_from_the_frontend_folder(client) -> None:
    r = client.get("/", follow_redirects=False)
    assert r.status_code in (302, 307) and r.headers["location"] == "/ui/episodes.html"
    r = client.get("/ui/assets/common.js")
    assert r.status_code == 200 and "javascript" in r.headers["content-type"]
    assert client.get("/ui/no-such-page.html").status_code == 404
