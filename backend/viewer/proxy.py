"""The service's door to the replay viewer: a reverse proxy under ``/viewer/`` for viser's page (HTTP) and
its websocket, letting in exactly whom the API would let read (docs/viewer.md).

viser has no authentication and binds localhost. A link's ticket (``backend.viewer.tickets``) opened here
sets an HttpOnly, SameSite=Strict cookie (path ``/viewer``) and redirects to ``/viewer/episode/N/`` (the
ticket leaves the address bar and the history; ``backend.viewer.paths`` says why the path); every later
page request and the websocket need that cookie — 401 without. With ``CASOG_REQUIRE_AUTH`` off the API
refuses nobody, and so neither does the proxy — but a ticket or cookie that is sent is always checked (as
a sent API token is).

Every request upstream carries a fresh challenge and this proxy's proof (the viewer refuses anything
else), and nothing is passed on from an answer without the viewer's proof (``backend.viewer.identity``):
502 ``viewer_mismatch``. viser's page goes out with a Content-Security-Policy that lets only its own
bundle run (``backend.viewer.csp``); everything else under ``/viewer/`` with one that lets nothing run.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from urllib.parse import urlsplit

from fastapi import APIRouter, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import JSONResponse, RedirectResponse, Response
from starlette.concurrency import run_in_threadpool

from backend.runtime import Runtime
from backend.viewer import csp, identity, tickets
from backend.viewer.paths import PREFIX, parse_preselect_path, preselect_path, query_preselect, upstream_query

log = logging.getLogger("casog.viewer.proxy")

COOKIE = "casog_viewer"
_HOP_HEADERS = {"content-type", "content-encoding", "cache-control", "etag", "last-modified"}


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
        if await run_in_threadpool(tickets.authorize, rt, value, tickets.SESSION) is None:
            return False, "the viewer session has expired or was revoked: open the viewer from the episode page again"
        return True, None
    if rt.settings.require_auth:
        return False, "open the viewer from the episode page (GET /api/v1/viewer/link gives a link)"
    return True, None


def _mismatch(upstream: str) -> str:
    """Log that the viewer at ``upstream`` did not prove this deployment's key; the message to answer."""
    log.error("viewer upstream %s did not prove this deployment's key: refused", upstream)
    return identity.mismatch_message(upstream)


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
        grant = await run_in_threadpool(tickets.authorize, rt, ticket, tickets.TICKET)
        if grant is None:
            return _unauthorized("this viewer link is invalid or has expired: open it from the episode page again")
        to = f"{PREFIX}/{preselect_path(query_preselect(request.query_params))}"
        resp = RedirectResponse(to, status_code=303,
                                headers={"Referrer-Policy": "no-referrer", "Cache-Control": "no-store"})
        resp.set_cookie(COOKIE, tickets.issue_cookie(s, grant), max_age=int(s.viewer_cookie_ttl_s), path=PREFIX,
                        httponly=True, samesite="strict", secure=request.url.scheme == "https")
        return resp
    ok, why = await _cookie_grant(rt, request.cookies)
    if not ok:
        return _unauthorized(why or "unauthorized")
    if pre := query_preselect(request.query_params):  # ?episode=N without a ticket: move it into the path
        return RedirectResponse(f"{PREFIX}/{preselect_path(pre)}", status_code=303)
    upstream_path = "/" if parse_preselect_path(path) is not None else f"/{path}"
    return await _forward_http(s.resolved_viewer_upstream + upstream_path, request, identity.instance_key(s))


async def _forward_http(url: str, request: Request, key: bytes) -> Response:
    import httpx

    challenge, proof = identity.upstream_headers(key)
    headers = {"Accept-Encoding": request.headers.get("accept-encoding", "identity"), **proof}
    try:
        async with httpx.AsyncClient(timeout=30.0) as http:
            async with http.stream("GET", url, headers=headers) as r:
                # read nothing of a stranger's
                if not identity.proof_ok(key, challenge, r.headers.get(identity.PROOF_HEADER)):
                    message = _mismatch(f"{r.url.scheme}://{r.url.netloc.decode()}")
                    return JSONResponse({"error": {"code": "viewer_mismatch", "message": message}},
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
    html = r.status_code == 200 and r.headers.get("content-type", "").lower().startswith("text/html")
    out["content-security-policy"] = (await run_in_threadpool(csp.policy_for_body, body,
                                                              r.headers.get("content-encoding"))
                                      if html else csp.OTHER)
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
    url = f"{base}/{upstream_query(pre)}"
    offered = websocket.scope.get("subprotocols") or []
    challenge, proof = identity.upstream_headers(identity.instance_key(rt.settings))
    try:
        upstream = await connect(url, subprotocols=offered or None, max_size=None, compression=None,
                                 open_timeout=10, additional_headers=proof)
    except (TimeoutError, OSError, websockets.exceptions.WebSocketException) as e:
        log.warning("viewer upstream %s: %s", url, e)
        return await _deny(websocket, 502, "the replay viewer is not running")
    if not identity.proof_ok(identity.instance_key(rt.settings), challenge,
                             upstream.response.headers.get(identity.PROOF_HEADER)):
        await upstream.close()
        return await _deny(websocket, 502, _mismatch(rt.settings.resolved_viewer_upstream))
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
