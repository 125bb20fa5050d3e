"""Secure by default (issue 10, items 1, 2 and the headers of 8): authentication on unless turned off on a
loopback address, Host and Origin checks, no token minted while authentication is off, the sign-in link's
token, the security headers and ``/docs`` from local files."""

from __future__ import annotations

import logging
import os
import re
import stat
import uuid
from html.parser import HTMLParser
from pathlib import Path

import pytest
from pydantic import ValidationError
from sqlalchemy import func, select
from typer.testing import CliRunner

from backend import models
from backend.runtime import Runtime
from backend.settings import Settings
from tests.backend.conftest import make_settings
from tests.backend.fakes import make_episode, upload

REPO = Path(__file__).resolve().parents[2]
ADMIN = "casog_admin_" + "s" * 32


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def client_for(settings: Settings, base_url: str = "http://testserver"):
    """A TestClient on its own runtime; closes both."""
    from contextlib import contextmanager

    from fastapi.testclient import TestClient

    from backend.app import create_app

    @contextmanager
    def run():
        rt = Runtime(settings)
        try:
            with TestClient(create_app(runtime=rt), base_url=base_url) as c:
                c.runtime = rt
                yield c
        finally:
            rt.close()

    return run()


# ----------------------------------------------------------------------------- authentication on by default

def test_authentication_is_on_unless_turned_off() -> None:
    assert Settings(_env_file=None).require_auth


@pytest.mark.parametrize("host", ["127.0.0.1", "127.3.2.1", "::1", "[::1]", "localhost"])
def test_authentication_may_be_off_on_a_loopback_host(host: str) -> None:
    assert not Settings(_env_file=None, host=host, require_auth=False).require_auth


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "", "192.168.1.20", "lab.example", "localhost.evil.example"])
def test_authentication_off_on_any_other_host_is_refused(host: str) -> None:
    with pytest.raises(ValidationError, match="CASOG_REQUIRE_AUTH=false is allowed only on a loopback address"):
        Settings(_env_file=None, host=host, require_auth=False)
    assert Settings(_env_file=None, host=host).require_auth  # with authentication: fine


def test_serve_refuses_to_start_on_every_interface_with_auth_off(tmp_path: Path) -> None:
    from casog.cli import app

    env = {"CASOG_REQUIRE_AUTH": "false", "CASOG_DATA_DIR": str(tmp_path / "data"),
           "CASOG_DATABASE_URL": f"sqlite:///{tmp_path / 'casog.db'}"}
    r = CliRunner().invoke(app, ["serve", "--host", "0.0.0.0", "--no-viewer"], env=env)
    assert r.exit_code == 2, r.output
    assert "refuses to start" in r.output and "loopback" in r.output and "'0.0.0.0'" in r.output
    assert not (tmp_path / "casog.db").exists()  # refused before anything was created
    r = CliRunner().invoke(app, ["serve", "--no-viewer"], env={**env, "CASOG_HOST": "10.1.2.3"})
    assert r.exit_code == 2 and "'10.1.2.3'" in r.output, r.output


def test_auth_off_says_so_in_the_banner_and_the_log(db_url: str, tmp_path: Path, caplog) -> None:
    from backend.bootstrap import sign_in_token
    from backend.cli import _banner

    settings = make_settings(db_url, tmp_path)
    assert not settings.require_auth
    with caplog.at_level(logging.WARNING, logger="casog.app"), client_for(settings) as c:
        text = _banner(c.runtime, "127.0.0.1", 8000, sign_in_token(c.runtime))
    assert "WARNING: authentication is OFF" in text and "auth:     OFF" in text and "token=" not in text
    assert any("AUTHENTICATION IS OFF" in r.getMessage() for r in caplog.records)


# ----------------------------------------------------------------------------- the sign-in link

def test_sign_in_link_token_is_kept_owner_only_and_renewed_once_revoked(db_url: str, tmp_path: Path) -> None:
    from backend.bootstrap import sign_in_token
    from backend.cli import _banner
    from backend.services import tokens

    with client_for(make_settings(db_url, tmp_path, require_auth=True, host="0.0.0.0", allowed_hosts=[])) as c:
        rt = c.runtime
        first = sign_in_token(rt)
        path = rt.settings.data_dir / "signin.token"
        assert first and path.read_text().strip() == first
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
        assert sign_in_token(rt) == first  # the next start prints the same link
        page = re.sub(r"\s+", " ", (REPO / "frontend" / "signin.html").read_text())  # and the sign-in page says so
        assert ("<code>casog serve</code> prints a sign-in link with an admin token each time it starts (the same "
                "token until it is revoked") in page and " once" not in page
        text = _banner(rt, "0.0.0.0", 8000, first)
        assert f"open http://127.0.0.1:8000/ui/signin.html#token={first}\n" in text
        assert "every interface" in text and "any Host name" in text
        who = c.get("/api/v1/auth/whoami", headers=bearer(first)).json()
        assert who["scopes"] == ["admin"] and who["auth_required"]

        with rt.sessions() as db:
            tokens.revoke(db, tokens.authenticate(db, first).id)
        second = sign_in_token(rt)
        assert second and second != first and path.read_text().strip() == second
        assert c.get("/api/v1/auth/whoami", headers=bearer(first)).status_code == 401
        assert c.get("/api/v1/auth/whoami", headers=bearer(second)).status_code == 200


def test_no_sign_in_token_with_auth_off_or_an_admin_token(db_url: str, tmp_path: Path) -> None:
    from backend.bootstrap import sign_in_token
    from backend.cli import _banner

    with client_for(make_settings(db_url, tmp_path, require_auth=True, admin_token=ADMIN)) as c:
        assert sign_in_token(c.runtime) is None
        assert "with CASOG_ADMIN_TOKEN" in _banner(c.runtime, "127.0.0.1", 8000, None)
        assert not (c.runtime.settings.data_dir / "signin.token").exists()


def test_the_sign_in_page_and_the_pages_have_the_link_code() -> None:
    """The link is read from the fragment (never sent to the server) by the module every page loads."""
    common = (REPO / "frontend/assets/common.js").read_text()
    assert "export const linkToken = takeLinkToken();" in common and "location.hash" in common
    assert "history.replaceState" in common
    assert 'src="assets/signin.js"' in (REPO / "frontend/signin.html").read_text()


# ----------------------------------------------------------------------------- tokens minted with auth off

def test_no_token_is_minted_while_auth_is_off_so_none_survives_into_auth_on(db_url: str, tmp_path: Path) -> None:
    off = make_settings(db_url, tmp_path)
    with client_for(off) as c:
        r = c.post("/api/v1/tokens", json={"name": "mine", "scopes": ["admin"]})
        assert r.status_code == 403, r.text
        assert "not minted while authentication is off" in r.json()["error"]["message"]
        assert "token" not in r.json()
        with c.runtime.sessions() as db:
            assert db.scalar(select(func.count()).select_from(models.ApiToken)) == 0
    # the same database, authentication on: the anonymous caller of before has nothing to get in with
    with client_for(make_settings(db_url, tmp_path, require_auth=True, admin_token=ADMIN)) as c:
        assert c.get("/api/v1/episodes").status_code == 401
        assert c.post("/api/v1/tokens", json={"name": "mine", "scopes": ["admin"]}).status_code == 401
        with c.runtime.sessions() as db:
            assert [t.name for t in db.scalars(select(models.ApiToken))] == ["admin"]
        r = c.post("/api/v1/tokens", json={"name": "robot", "scopes": ["robot"]}, headers=bearer(ADMIN))
        assert r.status_code == 201 and r.json()["token"].startswith("casog_")  # with auth on it works


# ----------------------------------------------------------------------------- Host header

@pytest.mark.parametrize("path", ["/api/v1/episodes", "/ui/episodes.html", "/readyz", "/docs"])
def test_a_foreign_host_is_refused(client, path: str) -> None:
    """DNS rebinding: a page on evil.example whose name now points at 127.0.0.1 sends Host: evil.example."""
    assert client.get(path).status_code == 200
    for host in ("evil.example", "evil.example:8000", "127.0.0.1.evil.example", "testserver.evil.example"):
        r = client.get(path, headers={"Host": host})
        assert r.status_code == 400, (host, r.status_code)
        assert r.json()["error"]["field"] == "host" and "CASOG_ALLOWED_HOSTS" in r.json()["error"]["message"]


def test_loopback_names_and_the_bound_host_are_allowed(db_url: str, tmp_path: Path) -> None:
    settings = make_settings(db_url, tmp_path, require_auth=True, admin_token=ADMIN, host="192.168.7.7",
                             allowed_hosts=[])
    with client_for(settings) as c:
        for host in ("127.0.0.1:8000", "localhost:8000", "LOCALHOST", "[::1]:8000", "192.168.7.7:8000"):
            assert c.get("/readyz", headers={"Host": host}).status_code == 200, host
        assert c.get("/readyz", headers={"Host": "192.168.7.8:8000"}).status_code == 400


def test_every_interface_answers_any_host_unless_names_are_set(db_url: str, tmp_path: Path,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    wildcard = make_settings(db_url, tmp_path, require_auth=True, host="0.0.0.0", allowed_hosts=[])
    assert wildcard.resolved_allowed_hosts is None  # auth is on there: rebinding gets no token
    with client_for(wildcard) as c:
        assert c.get("/readyz", headers={"Host": "casog.lab.example"}).status_code == 200
    monkeypatch.setenv("CASOG_ALLOWED_HOSTS", "casog.lab.example, other.example")  # a list, comma-separated
    named = Settings(_env_file=None, database_url=db_url, data_dir=tmp_path / "data", host="0.0.0.0",
                     embedded_worker=False)
    assert named.resolved_allowed_hosts >= {"casog.lab.example", "other.example", "localhost"}
    with client_for(named) as c:
        assert c.get("/readyz", headers={"Host": "casog.lab.example:8000"}).status_code == 200
        assert c.get("/readyz", headers={"Host": "evil.example:8000"}).status_code == 400


# ----------------------------------------------------------------------------- Origin on state-changing requests

@pytest.fixture
def queued_job(client) -> int:
    upload(client, [make_episode([0, 0, 5], seed=1, name="e1")])
    ds = client.post("/api/v1/datasets", json={"name": f"ds-{uuid.uuid4().hex[:6]}"}).json()["id"]
    r = client.post("/api/v1/jobs", json={"algorithm": "casog", "dataset_id": ds, "preset": "smoke", "seed": 1})
    assert r.status_code == 202, r.text
    return r.json()["id"]


@pytest.mark.parametrize("origin", ["http://evil.example", "https://testserver.evil.example", "null",
                                    "http://127.0.0.1:8000", "http://testserver:8080", "file://"])
def test_a_cross_site_form_post_cannot_cancel_a_job(client, queued_job: int, origin: str) -> None:
    """What an attacker's page sends with <form method=post action=http://127.0.0.1:8000/api/v1/jobs/1/cancel>."""
    r = client.post(f"/api/v1/jobs/{queued_job}/cancel", data={"x": "1"}, headers={"Origin": origin})
    assert r.status_code == 403, r.text
    assert r.json()["error"]["field"] == "origin"
    assert client.get(f"/api/v1/jobs/{queued_job}").json()["status"] == "queued"


@pytest.mark.parametrize("method", ["POST", "PUT", "PATCH", "DELETE"])
def test_every_state_changing_method_checks_the_origin(client, queued_job: int, method: str) -> None:
    r = client.request(method, f"/api/v1/jobs/{queued_job}", headers={"Origin": "http://evil.example"})
    assert r.status_code == 403
    assert r.json()["error"]["code"] == "forbidden"


def test_same_origin_and_originless_requests_pass(client, queued_job: int) -> None:
    # a page of this service (same scheme, host and port) ...
    r = client.post(f"/api/v1/jobs/{queued_job}/cancel", headers={"Origin": "http://testserver"})
    assert r.status_code == 200 and r.json()["status"] == "canceled"
    # ... a robot bridge or curl (no Origin) ...
    assert client.post("/api/v1/datasets", json={"name": f"ds-{uuid.uuid4().hex[:6]}"}).status_code == 201
    # ... and reads from anywhere (the browser keeps the answer from a foreign page: no CORS headers)
    r = client.get("/api/v1/episodes", headers={"Origin": "http://evil.example"})
    assert r.status_code == 200 and "access-control-allow-origin" not in r.headers


def test_allowed_origins_let_a_named_site_post(db_url: str, tmp_path: Path) -> None:
    with client_for(make_settings(db_url, tmp_path, allowed_origins=["https://portal.lab.example"])) as c:
        upload(c, [make_episode([0, 0, 5], seed=1, name="e1")])
        ok = c.post("/api/v1/datasets", json={"name": "a"}, headers={"Origin": "https://portal.lab.example"})
        assert ok.status_code == 201, ok.text
        assert c.post("/api/v1/datasets", json={"name": "b"},
                      headers={"Origin": "http://portal.lab.example"}).status_code == 403  # another scheme


def test_a_cross_site_websocket_is_refused(client) -> None:
    from starlette.websockets import WebSocketDisconnect

    with pytest.raises(WebSocketDisconnect) as e, client.websocket_connect(
            "/viewer/", headers={"Origin": "http://evil.example"}):
        pass
    assert e.value.code == 1008


# ----------------------------------------------------------------------------- headers and /docs

STRICT_SCRIPT = re.compile(r"script-src 'self';")


@pytest.mark.parametrize("path", ["/ui/episodes.html", "/ui/signin.html", "/ui/teleop.html", "/api/v1/episodes",
                                  "/readyz"])
def test_pages_and_answers_carry_the_security_headers(client, path: str) -> None:
    r = client.get(path)
    assert r.status_code == 200
    csp = r.headers["content-security-policy"]
    assert STRICT_SCRIPT.search(csp) and "frame-ancestors 'none'" in csp and "'unsafe-eval'" not in csp
    assert "unsafe-inline" not in csp.split("script-src", 1)[1].split(";", 1)[0]
    assert r.headers["x-frame-options"] == "DENY"
    assert r.headers["x-content-type-options"] == "nosniff"


def test_refusals_carry_the_headers_too(client) -> None:
    r = client.get("/readyz", headers={"Host": "evil.example"})
    assert r.status_code == 400 and r.headers["x-frame-options"] == "DENY"


class _Scripts(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.inline: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        names = dict(attrs)
        if tag == "script" and "src" not in names:
            self.inline.append("<script> without src")
        if tag == "style":
            self.inline.append("<style> element")
        self.inline += [f"{tag} {k}=" for k in names if k.startswith("on")]
        self.inline += [f"{tag} {k}=javascript:" for k, v in attrs if v and v.strip().lower().startswith("javascript:")]


@pytest.mark.parametrize("page", sorted(p.name for p in (REPO / "frontend").glob("*.html")))
def test_the_pages_need_no_inline_script_or_style_element(page: str) -> None:
    """What the CSP forbids, the pages must not use (style="..." attributes are allowed: style-src-attr)."""
    parser = _Scripts()
    parser.feed((REPO / "frontend" / page).read_text())
    assert parser.inline == []


def test_docs_are_served_from_local_files(client) -> None:
    r = client.get("/docs")
    assert r.status_code == 200 and "swagger-ui" in r.text
    refs = re.findall(r'(?:src|href)="([^"]+)"', r.text)
    assert refs and all(ref.startswith("/docs/") for ref in refs), refs  # nothing from a CDN
    for ref in refs:
        asset = client.get(ref)
        assert asset.status_code == 200 and len(asset.content) > 100, ref
    assert "SwaggerUIBundle" in client.get("/docs/assets/swagger-ui-bundle.js").text
    assert "/openapi.json" in client.get("/docs/init.js").text
    assert "<script>" not in r.text  # the CSP allows no inline script: the start-up script is a file
    assert client.get("/openapi.json").json()["openapi"].startswith("3.")
