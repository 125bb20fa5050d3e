"""The FastAPI app factory. ``create_app(settings)`` builds everything from the settings it is given."""

from __future__ import annotations

import functools
import logging
import math
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import APIRouter, Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from backend import __doc__ as backend_doc
from backend.api.deps import require_token
from backend.api.params import allowed_methods
from backend.api.routes import (
    algorithms,
    auth,
    datasets,
    episodes,
    health,
    hotspots,
    jobs,
    models,
    operators,
    people,
    phantoms,
    policy,
    sessions,
    teleop,
    tokens,
    viewer,
)
from backend.db import check_reachable, session_scope
from backend.errors import (
    API_ROUTE,
    DISK_FULL_MESSAGE,
    InsufficientStorage,
    OutOfMemory,
    ServiceError,
    TooLarge,
    disk_full,
    responses,
    scrub_paths,
    server_roots,
)
from backend.runtime import Runtime
from backend.security import HostOriginGuard, SecurityHeaders, mount_docs
from backend.settings import Settings, get_settings
from backend.viewer import proxy as viewer_proxy
from backend.viewer import tickets as viewer_tickets

log = logging.getLogger("casog.app")

API_PREFIX = "/api/v1"


class BodyLimit:
    """Refuse request bodies over ``limit`` bytes with 413, by Content-Length or while streaming."""

    def __init__(self, app: ASGIApp, limit: int):
        self.app, self.limit = app, limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        length = dict(scope["headers"]).get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.limit:
            return await _send_error(send, TooLarge(f"request body of {int(length)} bytes exceeds the limit of "
                                                    f"{self.limit}", field="body"))
        seen = 0
        started = False

        async def limited() -> Message:
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.limit:
                    raise _BodyTooLarge()
            return msg

        async def tracking_send(msg: Message) -> None:
            nonlocal started
            started = started or msg["type"] == "http.response.start"
            await send(msg)

        try:
            await self.app(scope, limited, tracking_send)
        except _BodyTooLarge:
            if not started:
                await _send_error(send, TooLarge(f"request body exceeds the limit of {self.limit}", field="body"))


class _BodyTooLarge(Exception):
    pass


async def _send_error(send: Send, err: ServiceError) -> None:
    resp = JSONResponse(err.body(), status_code=err.status)
    await send({"type": "http.response.start", "status": resp.status_code, "headers": resp.raw_headers})
    await send({"type": "http.response.body", "body": resp.body})


def startup(rt: Runtime) -> None:
    """Migrate, register the default phantom and the admin token, clean up after killed uploads."""
    from backend import migrate
    from backend.services import archives, phantoms, tokens

    s = rt.settings
    check_reachable(rt.engine)  # one line naming the database, not a driver traceback
    if s.migrate_on_start:
        migrate.upgrade(rt.engine)
    with session_scope(rt.sessions) as db:
        if s.register_default_phantom:
            from casog.sim.phantom import Phantom

            phantoms.register(db, rt.blobs, Phantom.default())
        if s.admin_token is not None:
            tokens.ensure(db, "admin", s.admin_token.get_secret_value())
    from backend.services import algorithms

    algorithms.catalog_json()  # GET /algorithms answers a constant: built here, once per process
    # Workers of a shared queue may be mid-commit: only old journals are theirs to lose.
    rt.recover(min_age_s=600.0 if s.queue_url else 0.0)
    archives.sweep(s.data_dir, min_age_s=600.0 if s.queue_url else 0.0)  # what killed exports/imports left
    with rt.sessions() as db:
        rt.policy.sync(db, force=True)


@functools.cache
def api_router() -> APIRouter:
    """The API's routes behind the token, assembled once per process and included by every app: they depend
    on no settings (a route reads the runtime from its request's app). FastAPI resolves every route's
    dependencies again each time a router is included without a prefix; once per app, that was 0.2–0.5 s
    of each app the tests create (hundreds of them), so the prefix is given where the app includes this."""
    api = APIRouter(dependencies=[Depends(require_token)], responses=responses(*API_ROUTE))
    for module in (auth, sessions, episodes, operators, datasets, jobs, algorithms, models, policy, phantoms, tokens,
                   people, teleop, viewer, hotspots):
        api.include_router(module.router)
    api.include_router(models.deployments_router)
    api.include_router(sessions.imports_router)
    return api


def create_app(settings: Settings | None = None, runtime: Runtime | None = None, *,
               started_up: bool = False) -> FastAPI:
    """The app; its lifespan runs ``startup`` on the runtime unless ``started_up`` says that ``runtime``
    has been through it already (``casog serve``: ``backend.bootstrap.prepare``)."""
    settings = settings or (runtime.settings if runtime else get_settings())
    if started_up and runtime is None:
        raise ValueError("started_up=True needs the runtime that was started up")

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        rt = runtime or Runtime(settings)
        app.state.runtime = rt
        if not started_up:
            startup(rt)
        if not settings.require_auth:
            log.warning("AUTHENTICATION IS OFF (CASOG_REQUIRE_AUTH=false): anyone on this machine can use the API "
                        "and steer the robot; allowed only because the service binds %s (loopback)", settings.host)
        if settings.embedded_worker and rt.queue.kind == "sqlite":
            rt.queue.start_consumer()
        try:
            yield
        finally:
            if runtime is None:
                rt.close()
            else:
                rt.queue.close()

    app = FastAPI(title="casog", version="0.1.0", lifespan=lifespan, docs_url=None, redoc_url=None,
                  description=(backend_doc or "").strip() + "\n\nThe robot-bridge contract: docs/bridge-contract.md.",
                  openapi_tags=[{"name": n} for n in ("sessions", "episodes", "operators", "datasets", "jobs",
                                                       "models", "deployments", "policy", "phantoms", "tokens", "auth", "viewer", "hotspots",
                                                       "health")])

    roots = server_roots(settings.data_dir)

    def error_response(body: dict, status_code: int, headers: dict | None = None) -> JSONResponse:
        """Every error body leaves through here: without a path of the server (``scrub_paths``)."""
        return JSONResponse(scrub_paths(body, roots), status_code=status_code, headers=headers)

    @app.exception_handler(ServiceError)
    async def service_error(_: Request, exc: ServiceError) -> JSONResponse:
        return error_response(exc.body(), exc.status)

    @app.exception_handler(MemoryError)
    async def memory_error(request: Request, _: MemoryError) -> JSONResponse:
        log.error("out of memory answering %s %s", request.method, request.url.path)
        err = OutOfMemory("the server has not the memory for this request now; retry later or send less")
        return error_response(err.body(), err.status)

    async def disk_full_error(request: Request, exc: Exception) -> JSONResponse:
        """A full disk (uploads, imports, registrations, a closed delivery: wherever blobs or rows are
        written) is a 507 the client can act on; any other OSError or database error stays a 500."""
        if not disk_full(exc):
            raise exc
        log.error("disk full answering %s %s: %s", request.method, request.url.path, exc)
        err = InsufficientStorage(DISK_FULL_MESSAGE)
        return error_response(err.body(), err.status)

    from sqlalchemy.exc import DBAPIError

    app.add_exception_handler(OSError, disk_full_error)
    app.add_exception_handler(DBAPIError, disk_full_error)

    @app.exception_handler(RequestValidationError)
    async def validation_error(_: Request, exc: RequestValidationError) -> JSONResponse:
        first = exc.errors()[0] if exc.errors() else {"msg": "invalid request", "loc": []}
        field = ".".join(str(p) for p in first.get("loc", []))
        return error_response({"error": {"code": "invalid", "message": first["msg"], "field": field,
                                         "details": jsonable(exc.errors())}}, 422)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        headers = getattr(exc, "headers", None)
        if exc.status_code == 405:  # Starlette names only the first route of the path's methods
            headers = {**(headers or {}), "Allow": allowed_methods(app.openapi()["paths"], request.url.path)}
        return error_response({"error": {"code": "http_error", "message": str(exc.detail)}}, exc.status_code,
                              headers)

    app.include_router(api_router(), prefix=API_PREFIX)
    app.include_router(auth.public_router, prefix=API_PREFIX, responses=responses(*API_ROUTE))  # no token: a link
    app.include_router(health.router)
    app.include_router(viewer_proxy.router)  # /viewer/: the replay viewer behind tickets (docs/viewer.md)
    viewer_tickets.keep_tickets_out_of_access_logs()
    mount_docs(app)  # Swagger UI from local files: the CDN is unreachable offline
    mount_pages(app, settings)
    app.add_middleware(BodyLimit, limit=settings.max_upload_bytes)
    app.add_middleware(HostOriginGuard, settings=settings)  # outer: before anything reads the body
    app.add_middleware(SecurityHeaders)  # outermost: the guard's refusals carry the headers too
    return app


def mount_pages(app: FastAPI, settings: Settings) -> None:
    """The browser pages (``frontend/``: static HTML, CSS and JS, no build step, nothing from a CDN) at ``/``."""
    from fastapi.responses import RedirectResponse
    from fastapi.staticfiles import StaticFiles

    root = settings.resolved_frontend_dir
    if not (root / "index.html").is_file():
        log.warning("no pages: %s has no index.html", root)
        return

    @app.get("/", include_in_schema=False)
    def index() -> RedirectResponse:
        return RedirectResponse("/ui/episodes.html")

    app.mount("/ui", StaticFiles(directory=root, html=True), name="ui")


def jsonable(obj):
    """``obj`` as JSON can hold it: a non-finite float (a NaN a client sent, echoed in a validation error's
    ``input``) as its name, so that the 422 it earns is not turned into a 500 by the encoder."""
    from fastapi.encoders import jsonable_encoder

    return _finite(jsonable_encoder(obj, custom_encoder={Exception: str}))


def _finite(obj):
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    if isinstance(obj, list):
        return [_finite(v) for v in obj]
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    return obj
