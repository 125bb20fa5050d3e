"""What keeps a browser from being turned against the service: the Host and Origin checks, the security
headers of every answer, and ``/docs`` from local assets (no CDN).

- **Host check** (DNS rebinding): a page on ``evil.example`` whose name is re-pointed at 127.0.0.1 reaches the
  service with ``Host: evil.example``; only the names of ``Settings.resolved_allowed_hosts`` pass (400).
- **Origin check** (cross-site requests): a browser names the page that sends a request in ``Origin``; a
  state-changing request (POST, PUT, PATCH, DELETE, and websocket handshakes) whose ``Origin`` is neither
  the service's own origin nor one of ``Settings.allowed_origins`` is refused (403). Requests without
  ``Origin`` — robot bridges, ``casog upload``, curl — pass: no browser sends them for another site.
- **Headers**: a Content-Security-Policy (scripts only from this origin, nothing inline: the pages have
  none; the replay viewer's page: viser's own bundle by hash, ``backend.viewer.csp``), ``X-Frame-Options: DENY``, ``X-Content-Type-Options: nosniff``, ``Referrer-Policy: no-referrer``.

docs/api.md ("Security") describes these for operators.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from urllib.parse import urlsplit

from fastapi import FastAPI
from fastapi.responses import JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from backend.errors import Forbidden, ServiceError
from backend.settings import Settings
from backend.viewer import csp as viewer_csp

STATE_CHANGING = frozenset({"POST", "PUT", "PATCH", "DELETE"})

PAGES_CSP = ("default-src 'self'; script-src 'self'; style-src 'self'; style-src-attr 'unsafe-inline'; "
             "img-src 'self' data: blob:; connect-src 'self'; font-src 'self'; object-src 'none'; "
             "base-uri 'none'; form-action 'self'; frame-ancestors 'none'")
"""The pages (``frontend/``): scripts and style sheets from this origin only; ``style="..."`` attributes
are allowed (the pages lay out with a few); camera frames and charts are ``blob:``/``data:`` images."""
DOCS_CSP = ("default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; img-src 'self' data:; "
            "connect-src 'self'; object-src 'none'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'")
"""Swagger UI (``/docs``) sets inline styles of its own."""
VIEWER_CSP = viewer_csp.OTHER
"""Under ``/viewer/``: what the proxy answers itself (errors, redirects) runs nothing; viser's page comes
with the policy the proxy sets for it (``backend.viewer.csp``: its own bundle only, by hash)."""


def host_name(host: str) -> str:
    """``[::1]:8000`` → ``::1``, ``Lab.Example.:8000`` → ``lab.example``."""
    host = host.strip().lower()
    if host.startswith("["):
        return host[1:].split("]", 1)[0]
    if host.count(":") == 1:
        host = host.split(":", 1)[0]
    return host.rstrip(".")


class HostOriginGuard:
    """Refuse a ``Host`` outside the allowed names (400) and a foreign ``Origin`` on a state-changing
    request or a websocket (403), before anything else reads the request."""

    def __init__(self, app: ASGIApp, settings: Settings):
        self.app = app
        self.hosts = settings.resolved_allowed_hosts
        self.origins = frozenset(o.rstrip("/").lower() for o in settings.allowed_origins)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        headers = {k.decode(): v.decode("latin-1") for k, v in scope["headers"] if k in (b"host", b"origin")}
        host = headers.get("host")
        if self.hosts is not None and host is not None and host_name(host) not in self.hosts:
            return await _refuse(scope, send, ServiceError(
                f"Host {host!r} is not one this service answers to; add its name to CASOG_ALLOWED_HOSTS if it "
                "should be", field="host"))
        origin = headers.get("origin")
        if (origin is not None and (scope["type"] == "websocket" or scope["method"] in STATE_CHANGING)
                and not self._same_site(origin, host)):
            return await _refuse(scope, send, Forbidden(
                f"cross-origin request from {origin!r} refused; add the origin to CASOG_ALLOWED_ORIGINS if its "
                "pages should send requests here", field="origin"))
        return await self.app(scope, receive, send)

    def _same_site(self, origin: str, host: str | None) -> bool:
        origin = origin.strip().rstrip("/").lower()
        if origin in self.origins:
            return True
        parts = urlsplit(origin)
        if parts.scheme not in ("http", "https") or not parts.netloc:
            return False  # "null" (a sandboxed frame, a file:// page) and anything odd
        return host is not None and parts.netloc == host.strip().lower()


class SecurityHeaders:
    """Add the security headers to every HTTP answer that does not set them itself."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        path = scope["path"]
        csp = DOCS_CSP if path == "/docs" else VIEWER_CSP if path.startswith("/viewer") else PAGES_CSP
        extra = [(b"content-security-policy", csp.encode()), (b"x-frame-options", b"DENY"),
                 (b"x-content-type-options", b"nosniff"), (b"referrer-policy", b"no-referrer")]

        async def with_headers(msg: Message) -> None:
            if msg["type"] == "http.response.start":
                present = {k.lower() for k, _ in msg.get("headers", [])}
                msg["headers"] = list(msg.get("headers", [])) + [(k, v) for k, v in extra if k not in present]
            await send(msg)

        await self.app(scope, receive, with_headers)


async def _refuse(scope: Scope, send: Send, err: ServiceError) -> None:
    if scope["type"] == "websocket":  # closing before the accept answers the handshake with 403
        await send({"type": "websocket.close", "code": 1008, "reason": err.message[:120]})
        return
    resp = JSONResponse(err.body(), status_code=err.status)
    await send({"type": "http.response.start", "status": resp.status_code, "headers": resp.raw_headers})
    await send({"type": "http.response.body", "body": resp.body})


# ----------------------------------------------------------------------------- /docs, offline

SWAGGER_INIT_JS = """\
// Swagger UI for the casog API; a token of the pages' sign-in (this tab or "keep me signed in") is sent along.
const token = sessionStorage.getItem("casog.token") || localStorage.getItem("casog.token");
window.ui = SwaggerUIBundle({
  url: "/openapi.json",
  dom_id: "#swagger-ui",
  deepLinking: true,
  showExtensions: true,
  presets: [SwaggerUIBundle.presets.apis, SwaggerUIBundle.SwaggerUIStandalonePreset],
  layout: "BaseLayout",
  requestInterceptor: (req) => {
    if (token && !req.headers.Authorization) req.headers.Authorization = "Bearer " + token;
    return req;
  },
});
"""

DOCS_HTML = """<!doctype html>
<html lang="en">
<head>
  <meta charset="utf-8">
  <meta name="viewport" content="width=device-width, initial-scale=1">
  <title>casog API</title>
  <link rel="stylesheet" href="/docs/assets/swagger-ui.css">
  <link rel="icon" type="image/png" href="/docs/assets/favicon-32x32.png">
</head>
<body>
  <div id="swagger-ui"></div>
  <script src="/docs/assets/swagger-ui-bundle.js"></script>
  <script src="/docs/init.js"></script>
</body>
</html>
"""


def swagger_ui_dir() -> Path:
    """Swagger UI's files as the pinned ``swagger-ui-py`` package ships them (found without importing it:
    its ``__init__`` pulls in jinja2 for features we do not use)."""
    spec = importlib.util.find_spec("swagger_ui")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("swagger-ui-py is not installed (pip install -c constraints.txt -e '.[server]')")
    return Path(next(iter(spec.submodule_search_locations))) / "static"


def mount_docs(app: FastAPI) -> None:  # an app built with docs_url=None
    """``/docs``: Swagger UI from local files, its start-up script a file too (the CSP allows no inline one)."""
    from fastapi.responses import HTMLResponse, Response
    from fastapi.staticfiles import StaticFiles

    @app.get("/docs", include_in_schema=False)
    def docs() -> HTMLResponse:
        return HTMLResponse(DOCS_HTML)

    @app.get("/docs/init.js", include_in_schema=False)
    def docs_init() -> Response:
        return Response(SWAGGER_INIT_JS, media_type="text/javascript")

    app.mount("/docs/assets", StaticFiles(directory=swagger_ui_dir()), name="docs-assets")
