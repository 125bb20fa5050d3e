"""The service's door to the replay viewer: signed tickets and cookies, and a reverse proxy under ``/viewer/``
for viser's page (HTTP) and its websocket.

viser has no authentication and binds localhost; the service lets in exactly whom it would let read:

1. ``GET /api/v1/viewer/link?episode_id=N`` (scope ``read``) answers ``/viewer/?ticket=T&episode=N``. The
   ticket is an HMAC-signed ``(kind, expiry, token id, nonce)``, valid ``CASOG_VIEWER_TICKET_TTL_S``.
2. Opening it, the proxy checks the ticket, sets an HttpOnly, SameSite=Strict cookie (a signed value of
   the same form, valid ``CASOG_VIEWER_COOKIE_TTL_S``, path ``/viewer``) and redirects to
   ``/viewer/episode/N/`` — the ticket leaves the address bar and the history.
3. Every later page request and the websocket need the cookie; each check also asks the database that the
   token it was issued to is still live and may read (a revoked token's cookie stops working). 401 without.

A ticket opens once (its nonce is recorded in ``used_viewer_tickets``, shared by every API process), and
never reaches the access log (:func:`keep_tickets_out_of_access_logs` blanks ``ticket=`` in uvicorn's).

The proxy also checks that it talks to *its own* viewer, not another deployment's that happens to hold
the port: every request upstream carries a fresh challenge, and the answer must carry
``HMAC(instance key, challenge)`` (:func:`instance_key`; the viewer adds it in ``app.ReplayViewer``).
An answer without it is refused with 502 ``viewer_mismatch``.

With ``CASOG_REQUIRE_AUTH`` off the API refuses nobody, and so neither does the proxy — but a ticket or
cookie that is sent is always checked (as a sent API token is).

Why the preselection sits in the path: viser's client opens its websocket at the page's address without
the query (``location.href`` minus ``?...``), and the server gives a client handle no request data. With
``/viewer/episode/N/model/M/`` the websocket comes to ``/viewer/episode/N/model/M``; the proxy forwards it
upstream as ``/?episode=N&model=M``, where the viewer reads it (``app.connection_query``).
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import datetime as dt
import hashlib
import hmac
import logging
import os
import re
import secrets
import time
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlencode, urlsplit

from fastapi import APIRouter, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import JSONResponse, RedirectResponse, Response
from starlette.concurrency import run_in_threadpool

from backend import models
from backend.runtime import Runtime
from backend.services import tokens
from backend.settings import Settings

log = logging.getLogger("casog.viewer.proxy")

PREFIX = "/viewer"
COOKIE = "casog_viewer"
TICKET, SESSION = "t", "c"  # the two kinds of signed value: a link's ticket, a browser's cookie
PRESELECT_KEYS = ("episode", "model", "compare")
"""What a viewer address may preselect: episode A, the TD model, episode B beside A."""
_HOP_HEADERS = {"content-type", "content-encoding", "cache-control", "etag", "last-modified"}


# ---- signed values -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Grant:
    """Whom a valid ticket or cookie was issued to (``token_id`` None: no token, authentication off)."""

    token_id: int | None
    expires: int
    nonce: str = field(default="", compare=False)


def secret_key(settings: Settings) -> bytes:
    """``CASOG_VIEWER_SECRET``, else a random key kept in ``data_dir/viewer.key`` (made once, mode 0600)."""
    if settings.viewer_secret is not None:
        return hashlib.sha256(settings.viewer_secret.get_secret_value().encode()).digest()
    path = settings.data_dir / "viewer.key"
    try:
        return bytes.fromhex(path.read_text().strip())
    except FileNotFoundError:
        pass
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:  # another API process made it first
        return bytes.fromhex(path.read_text().strip())
    with os.fdopen(fd, "w") as f:
        f.write(secrets.token_hex(32))
    return bytes.fromhex(path.read_text().strip())


def _mac(key: bytes, payload: str) -> str:
    digest = hmac.new(key, payload.encode(), hashlib.sha256).digest()
    return base64.urlsafe_b64encode(digest).rstrip(b"=").decode()


def sign(key: bytes, kind: str, token_id: int | None, ttl_s: float, now: float | None = None) -> str:
    """A signed, URL-safe ``kind.expiry.token.nonce.mac``."""
    expires = int((time.time() if now is None else now) + ttl_s)
    payload = f"{kind}.{expires}.{'-' if token_id is None else token_id}.{secrets.token_hex(8)}"
    return f"{payload}.{_mac(key, payload)}"


def verify(key: bytes, value: str, kind: str, now: float | None = None) -> Grant | None:
    """The grant of a signed value of this ``kind`` that is intact and not expired, else None."""
    parts = value.split(".")
    if len(parts) != 5:
        return None
    payload, mac = ".".join(parts[:4]), parts[4]
    if not hmac.compare_digest(_mac(key, payload), mac):
        return None
    k, expires, token, nonce = parts[:4]
    if k != kind or not expires.isdigit() or not (token == "-" or token.isdigit()):
        return None
    if int(expires) <= (time.time() if now is None else now):
        return None
    return Grant(None if token == "-" else int(token), int(expires), nonce)


def redeem(rt: Runtime, grant: Grant) -> bool:
    """Use a ticket up: true the first time its nonce is seen (by any API process), false after."""
    from sqlalchemy import delete
    from sqlalchemy.exc import IntegrityError

    now = models.utcnow()
    with rt.sessions() as db:
        db.execute(delete(models.UsedViewerTicket).where(models.UsedViewerTicket.expires_at < now))
        db.add(models.UsedViewerTicket(nonce=grant.nonce, expires_at=dt.datetime.fromtimestamp(grant.expires, dt.UTC)))
        try:
            db.commit()
        except IntegrityError:
            db.rollback()
            return False
    return True


def authorize(rt: Runtime, value: str, kind: str) -> Grant | None:
    """``verify``, and the token it was issued to still live with scope ``read`` (checked every time);
    a ticket also must not have been opened before (:func:`redeem`)."""
    grant = verify(secret_key(rt.settings), value, kind)
    if grant is None:
        return None
    if grant.token_id is None:
        if rt.settings.require_auth:
            return None
    else:
        with rt.sessions() as db:
            row = db.get(models.ApiToken, grant.token_id)
            if row is None or row.revoked or not tokens.allows(row, "read"):
                return None
    if kind == TICKET and not redeem(rt, grant):
        return None
    return grant


# ---- the viewer's identity ------------------------------------------------------------------------------

CHALLENGE_HEADER = "X-Casog-Viewer-Challenge"
PROOF_HEADER = "X-Casog-Viewer-Proof"


def _database_identity(url: str) -> str:
    """The database URL, a relative SQLite path made absolute (two folders' ``./data/casog.db`` differ)."""
    from sqlalchemy.engine import make_url

    u = make_url(url)
    if u.get_backend_name() == "sqlite" and u.database and u.database != ":memory:":
        u = u.set(database=str(Path(u.database).resolve()))
    return u.render_as_string(hide_password=True)


def instance_key(settings: Settings) -> bytes:
    """The key the viewer proves itself with: ``CASOG_VIEWER_INSTANCE_KEY``, else derived from the viewer
    secret (shared by this deployment's processes) and its database, so another deployment's viewer —
    another data folder, another database — never passes for this one's."""
    if settings.viewer_instance_key is not None:
        return hashlib.sha256(settings.viewer_instance_key.get_secret_value().encode()).digest()
    return hmac.new(secret_key(settings), b"viewer-instance\0" + _database_identity(settings.database_url).encode(),
                    hashlib.sha256).digest()


def new_challenge() -> str:
    return secrets.token_urlsafe(18)


def prove(key: bytes, challenge: str) -> str:
    """What the viewer answers to ``challenge`` (in ``PROOF_HEADER``)."""
    return _mac(key, f"viewer-proof.{challenge}")


def proof_ok(key: bytes, challenge: str, proof: str | None) -> bool:
    return proof is not None and hmac.compare_digest(prove(key, challenge), proof)


def probe(upstream: str, key: bytes, timeout_s: float = 2.0) -> str:
    """``ours`` (the viewer at ``upstream`` proves this key), ``foreign`` (something answers, without the
    proof) or ``down`` (nothing answers)."""
    import httpx

    challenge = new_challenge()
    try:  # a path no viewer serves: a small 404, still with the proof (viser's page is 0.8 MB)
        r = httpx.get(f"{upstream.rstrip('/')}/casog-viewer-probe", headers={CHALLENGE_HEADER: challenge},
                      timeout=timeout_s)
    except httpx.HTTPError:
        return "down"
    return "ours" if proof_ok(key, challenge, r.headers.get(PROOF_HEADER)) else "foreign"


def _mismatch_message(upstream: str) -> str:
    return (f"the replay viewer at {upstream} is not this deployment's (it cannot prove this service's viewer "
            "key): another instance's viewer may hold the port — restart this one's (casog viewer) or set "
            "CASOG_VIEWER_PORT / CASOG_VIEWER_UPSTREAM")


# ---- tickets stay out of the access log -------------------------------------------------------------------

_TICKET_IN_URL = re.compile(r"(ticket=)[^&\s\"']+")


class _RedactTickets(logging.Filter):
    """Blanks ``ticket=...`` in the arguments of an access-log line (``GET /viewer/?ticket=...``)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.args, tuple):
            record.args = tuple(_TICKET_IN_URL.sub(r"\1[redacted]", a) if isinstance(a, str) else a
                                for a in record.args)
        elif isinstance(record.msg, str):
            record.msg = _TICKET_IN_URL.sub(r"\1[redacted]", record.msg)
        return True


def keep_tickets_out_of_access_logs(logger_name: str = "uvicorn.access") -> None:
    """Install the redaction on uvicorn's access log (once; the app factory calls it)."""
    logger = logging.getLogger(logger_name)
    if not any(isinstance(f, _RedactTickets) for f in logger.filters):
        logger.addFilter(_RedactTickets())


def issue_ticket(settings: Settings, token: models.ApiToken | None) -> str:
    return sign(secret_key(settings), TICKET, None if token is None else token.id, settings.viewer_ticket_ttl_s)


# ---- addresses -----------------------------------------------------------------------------------------


def preselect(values: dict[str, int | None]) -> dict[str, int]:
    return {k: int(values[k]) for k in PRESELECT_KEYS if values.get(k) is not None}


def preselect_path(values: dict[str, int]) -> str:
    """``{"episode": 3, "model": 1}`` → ``episode/3/model/1/`` (what follows ``/viewer/``)."""
    return "".join(f"{k}/{v}/" for k, v in preselect(values).items())


def parse_preselect_path(path: str) -> dict[str, int] | None:
    """The inverse of ``preselect_path``; None for a path that is not one (e.g. an asset's)."""
    parts = [p for p in path.split("/") if p]
    if len(parts) % 2:
        return None
    out: dict[str, int] = {}
    for k, v in zip(parts[::2], parts[1::2], strict=True):
        if k not in PRESELECT_KEYS or k in out or not v.isdigit():
            return None
        out[k] = int(v)
    return out


def link(settings: Settings, token: models.ApiToken | None, episode_id: int, model_id: int | None,
         compare_id: int | None = None) -> str:
    """The address ``GET /api/v1/viewer/link`` answers: ``/viewer/?ticket=...&episode=N[&model=M]``."""
    q = {"ticket": issue_ticket(settings, token),
         **preselect({"episode": episode_id, "model": model_id, "compare": compare_id})}
    return f"{PREFIX}/?{urlencode(q)}"


def _query_preselect(request: Request) -> dict[str, int]:
    out = {}
    for k in PRESELECT_KEYS:
        v = request.query_params.get(k)
        if v is not None and v.isdigit():
            out[k] = int(v)
    return out


# ---- the proxy -----------------------------------------------------------------------------------------

router = APIRouter(prefix=PREFIX, include_in_schema=False)


def _unauthorized(message: str) -> JSONResponse:
    resp = JSONResponse({"error": {"code": "unauthorized", "message": message}}, status_code=401,
                        headers={"Cache-Control": "no-store"})
    resp.delete_cookie(COOKIE, path=PREFIX)
    return resp


async def _cookie_grant(rt: Runtime, cookies: dict[str, str]) -> tuple[bool, str | None]:
    """(allowed, why not)."""
    value = cookies.get(COOKIE)
    if value is not None:
        if await run_in_threadpool(authorize, rt, value, SESSION) is None:
            return False, "the viewer session has expired or was revoked: open the viewer from the episode page again"
        return True, None
    if rt.settings.require_auth:
        return False, "open the viewer from the episode page (GET /api/v1/viewer/link gives a link)"
    return True, None


@router.get("")
async def viewer_root() -> RedirectResponse:
    return RedirectResponse(f"{PREFIX}/", status_code=307)


@router.get("/{path:path}")
async def viewer_page(request: Request, path: str) -> Response:
    """viser's page, for a valid ticket (then a cookie is set) or cookie; 401 otherwise."""
    rt: Runtime = request.app.state.runtime
    s = rt.settings
    ticket = request.query_params.get("ticket")
    if ticket is not None:
        grant = await run_in_threadpool(authorize, rt, ticket, TICKET)
        if grant is None:
            return _unauthorized("this viewer link is invalid or has expired: open it from the episode page again")
        resp = RedirectResponse(f"{PREFIX}/{preselect_path(_query_preselect(request))}", status_code=303,
                                headers={"Referrer-Policy": "no-referrer", "Cache-Control": "no-store"})
        resp.set_cookie(COOKIE, sign(secret_key(s), SESSION, grant.token_id, s.viewer_cookie_ttl_s),
                        max_age=int(s.viewer_cookie_ttl_s), path=PREFIX, httponly=True, samesite="strict",
                        secure=request.url.scheme == "https")
        return resp
    ok, why = await _cookie_grant(rt, request.cookies)
    if not ok:
        return _unauthorized(why or "unauthorized")
    if pre := _query_preselect(request):  # ?episode=N without a ticket: move it into the path (see above)
        return RedirectResponse(f"{PREFIX}/{preselect_path(pre)}", status_code=303)
    upstream_path = "/" if parse_preselect_path(path) is not None else f"/{path}"
    return await _forward_http(s.resolved_viewer_upstream + upstream_path, request, instance_key(s))


async def _forward_http(url: str, request: Request, key: bytes) -> Response:
    import httpx

    challenge = new_challenge()
    headers = {"Accept-Encoding": request.headers.get("accept-encoding", "identity"), CHALLENGE_HEADER: challenge}
    try:
        async with httpx.AsyncClient(timeout=30.0) as http:
            async with http.stream("GET", url, headers=headers) as r:
                if not proof_ok(key, challenge, r.headers.get(PROOF_HEADER)):  # read nothing of a stranger's
                    upstream = f"{r.url.scheme}://{r.url.netloc.decode()}"
                    log.error("viewer upstream %s did not prove this deployment's key: refused", upstream)
                    return JSONResponse({"error": {"code": "viewer_mismatch", "message": _mismatch_message(upstream)}},
                                        status_code=502, headers={"Cache-Control": "no-store"})
                body = b"".join([chunk async for chunk in r.aiter_raw()])
    except httpx.HTTPError as e:
        log.warning("viewer upstream %s: %s", url, e)
        return JSONResponse({"error": {"code": "viewer_unavailable",
                                       "message": f"the replay viewer is not running ({type(e).__name__}); "
                                                  "start it with `casog viewer` (casog serve does)"}},
                            status_code=502)
    out = {k: v for k, v in r.headers.items() if k.lower() in _HOP_HEADERS}
    out.setdefault("cache-control", "no-store")
    return Response(body, status_code=r.status_code, headers=out)


def _same_origin(websocket: WebSocket) -> bool:
    """A browser sends Origin on a websocket; another site's page must not ride the cookie in."""
    origin = websocket.headers.get("origin")
    if origin is None:
        return True  # not a browser (the cookie is still needed)
    return urlsplit(origin).netloc == websocket.headers.get("host")


async def _deny(websocket: WebSocket, status: int, message: str) -> None:
    if "websocket.http.response" in websocket.scope.get("extensions", {}):
        await websocket.send_denial_response(JSONResponse({"error": {"code": "unauthorized" if status == 401
                                                                     else "refused", "message": message}},
                                                          status_code=status))
    else:
        await websocket.close(code=1008, reason=message[:120])


@router.websocket("")
@router.websocket("/{path:path}")
async def viewer_socket(websocket: WebSocket, path: str = "") -> None:
    """viser's websocket, relayed both ways, for a valid cookie (browsers send it on the upgrade)."""
    import websockets
    from websockets.asyncio.client import connect

    rt: Runtime = websocket.app.state.runtime
    if not _same_origin(websocket):
        return await _deny(websocket, 403, "cross-origin websocket refused")
    ok, why = await _cookie_grant(rt, websocket.cookies)
    if not ok:
        return await _deny(websocket, 401, why or "unauthorized")
    pre = parse_preselect_path(path) or {}
    base = rt.settings.resolved_viewer_upstream.replace("http://", "ws://", 1).replace("https://", "wss://", 1)
    url = f"{base}/" + (f"?{urlencode(pre)}" if pre else "")
    offered = websocket.scope.get("subprotocols") or []
    challenge = new_challenge()
    try:
        upstream = await connect(url, subprotocols=offered or None, max_size=None, compression=None,
                                 open_timeout=10, additional_headers={CHALLENGE_HEADER: challenge})
    except (TimeoutError, OSError, websockets.exceptions.WebSocketException) as e:
        log.warning("viewer upstream %s: %s", url, e)
        return await _deny(websocket, 502, "the replay viewer is not running")
    if not proof_ok(instance_key(rt.settings), challenge, upstream.response.headers.get(PROOF_HEADER)):
        await upstream.close()
        log.error("viewer upstream %s did not prove this deployment's key: refused", base)
        return await _deny(websocket, 502, _mismatch_message(rt.settings.resolved_viewer_upstream))
    await websocket.accept(subprotocol=upstream.subprotocol)

    async def browser_to_viewer() -> None:
        while True:
            msg = await websocket.receive()
            if msg["type"] == "websocket.disconnect":
                return
            data = msg.get("bytes")
            await upstream.send(data if data is not None else msg.get("text", ""))

    async def viewer_to_browser() -> None:
        async for data in upstream:
            if isinstance(data, bytes):
                await websocket.send_bytes(data)
            else:
                await websocket.send_text(data)

    tasks = [asyncio.create_task(browser_to_viewer()), asyncio.create_task(viewer_to_browser())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        await upstream.close()
        with contextlib.suppress(RuntimeError, WebSocketDisconnect):  # the browser may be gone already
            await websocket.close()
