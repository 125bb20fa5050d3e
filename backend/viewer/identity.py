"""One deployment, one viewer, reached only through its proxy: the challenge by which the proxy knows it
talks to *its own* viewer, and the proof by which the viewer knows a request comes from its proxy — both
sides of both.

Every request the proxy (or :func:`probe`) sends upstream carries a fresh challenge in ``CHALLENGE_HEADER``
and, in ``REQUEST_HEADER``, ``time.HMAC(instance key, time, challenge)`` (:func:`upstream_headers`). The
viewer (:func:`answering_challenges`, around viser's start) refuses with 403 — no page, no websocket — any
request whose ``Host`` is not one of its names (DNS rebinding), whose proof is missing, wrong or older than
``REQUEST_WINDOW_S``, or whose challenge it has seen before (a replay); it answers every request it lets in
with ``HMAC(instance key, challenge)`` in ``PROOF_HEADER``, and the proxy refuses an answer without a valid
one (502 ``viewer_mismatch``, :func:`mismatch_message`). The key (:func:`instance_key`) is what the
processes of one deployment share and another deployment does not.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import logging
import secrets
import threading
import time
from collections.abc import Iterable, Iterator
from pathlib import Path

from backend.security import host_name
from backend.settings import Settings
from backend.viewer.tickets import mac, secret_key

CHALLENGE_HEADER = "X-Casog-Viewer-Challenge"
PROOF_HEADER = "X-Casog-Viewer-Proof"
REQUEST_HEADER = "X-Casog-Viewer-Request"
REQUEST_WINDOW_S = 120.0
"""How old (or how far ahead, for clocks apart) a proxy's request proof may be."""

log = logging.getLogger("casog.viewer.identity")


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
    return mac(key, f"viewer-proof.{challenge}")


def proof_ok(key: bytes, challenge: str, proof: str | None) -> bool:
    return proof is not None and hmac.compare_digest(prove(key, challenge), proof)


def sign_request(key: bytes, challenge: str, now: float | None = None) -> str:
    """What the proxy sends in ``REQUEST_HEADER`` with ``challenge``: ``time.HMAC``."""
    ts = int(time.time() if now is None else now)
    return f"{ts}.{mac(key, f'viewer-request.{ts}.{challenge}')}"


def request_ok(key: bytes, challenge: str | None, signed: str | None, now: float | None = None) -> bool:
    """A request proof made with ``key`` for ``challenge``, within ``REQUEST_WINDOW_S`` of now."""
    if not challenge or not signed or "." not in signed:
        return False
    ts, sent = signed.split(".", 1)
    if not ts.isdigit() or abs((time.time() if now is None else now) - int(ts)) > REQUEST_WINDOW_S:
        return False
    return hmac.compare_digest(mac(key, f"viewer-request.{ts}.{challenge}"), sent)


def upstream_headers(key: bytes) -> tuple[str, dict[str, str]]:
    """(challenge, headers) for one request to the viewer: the challenge and the proof that this
    deployment's proxy sends it."""
    challenge = new_challenge()
    return challenge, {CHALLENGE_HEADER: challenge, REQUEST_HEADER: sign_request(key, challenge)}


def probe(upstream: str, key: bytes, timeout_s: float = 2.0) -> str:
    """``ours`` (the viewer at ``upstream`` proves this key), ``foreign`` (something answers, without the
    proof) or ``down`` (nothing answers)."""
    import httpx

    challenge, headers = upstream_headers(key)
    try:  # a path no viewer serves: a small 404, still with the proof (viser's page is 0.8 MB)
        r = httpx.get(f"{upstream.rstrip('/')}/casog-viewer-probe", headers=headers, timeout=timeout_s)
    except httpx.HTTPError:
        return "down"
    return "ours" if proof_ok(key, challenge, r.headers.get(PROOF_HEADER)) else "foreign"


def mismatch_message(upstream: str) -> str:
    return (f"the replay viewer at {upstream} is not this deployment's (it cannot prove this service's viewer "
            "key): another instance's viewer may hold the port — restart this one's (casog viewer) or set "
            "CASOG_VIEWER_PORT / CASOG_VIEWER_UPSTREAM")


# ---- the viewer's side --------------------------------------------------------------------------------------

_SERVE_PATCH = threading.Lock()


def viewer_host_names(settings: Settings) -> frozenset[str]:
    """The ``Host`` names the viewer answers to: the loopback names, its interface (unless a wildcard) and
    the host of ``CASOG_VIEWER_UPSTREAM`` (where the proxy finds it)."""
    from urllib.parse import urlsplit

    from backend.settings import LOOPBACK_NAMES, WILDCARD_HOSTS

    names = set(LOOPBACK_NAMES)
    if settings.viewer_host.strip("[]") not in WILDCARD_HOSTS:
        names.add(host_name(settings.viewer_host))
    upstream = urlsplit(settings.resolved_viewer_upstream).hostname
    if upstream:
        names.add(upstream.lower())
    return frozenset(names)


class RequestGate:
    """The viewer's door: a request passes only with a ``Host`` of ``hosts`` and a fresh, unused request
    proof of ``key`` (:func:`request_ok`). Challenges seen are kept for ``REQUEST_WINDOW_S`` (twice: a
    proof may be that far ahead too), at most ``max_seen``; past that the oldest go (and with them only the
    replay check of requests that are about to expire anyway)."""

    def __init__(self, key: bytes, hosts: Iterable[str], max_seen: int = 10_000):
        self.key, self.hosts, self.max_seen = key, frozenset(h.lower() for h in hosts), max_seen
        self._seen: dict[str, float] = {}
        self._lock = threading.Lock()

    def why_not(self, headers, now: float | None = None) -> str | None:
        """None for a request to let in (its challenge is used up); else why it is refused. ``headers``:
        the request's (``websockets.datastructures.Headers``); each of the three exactly once."""
        now = time.time() if now is None else now

        def one(name: str) -> str | None:
            values = headers.get_all(name)
            return values[0] if len(values) == 1 else None

        host = one("Host")
        if not host or host_name(host) not in self.hosts:
            return f"Host {host!r} is not this viewer's"
        challenge = one(CHALLENGE_HEADER)
        if not request_ok(self.key, challenge, one(REQUEST_HEADER), now):
            return "no valid proof of the service's proxy"
        with self._lock:
            if challenge in self._seen:
                return "a request proof used before"
            if len(self._seen) >= self.max_seen:
                for c in [c for c, t in self._seen.items() if t < now - 2 * REQUEST_WINDOW_S] or list(self._seen)[:1]:
                    del self._seen[c]
            self._seen[challenge] = now
        return None


@contextlib.contextmanager
def answering_challenges(key: bytes, hosts: Iterable[str] | None = None) -> Iterator[None]:
    """While a viser server starts inside: its websockets server lets in only the requests of this
    deployment's proxy (:class:`RequestGate`: ``hosts``, default the loopback names), refusing the rest
    with 403 before viser sees them — page, files and the websocket upgrade alike — and answers each
    request it lets in with ``prove(key, challenge)``.

    viser offers no hook for requests or response headers, so this lends it a
    ``websockets.asyncio.server.serve`` that wraps the ``process_request`` viser passes (its file server)
    and sets ``process_response`` — a private corner of viser 1.x (it calls that function by its module
    path); tests/backend/test_instances.py and test_viewer_hardening.py fail if an upgrade goes around it."""
    import http

    import websockets.asyncio.server as ws_server

    from backend.settings import LOOPBACK_NAMES

    gate = RequestGate(key, LOOPBACK_NAMES if hosts is None else hosts)
    original = ws_server.serve
    let_in: set[int] = set()  # connections whose request passed the gate (answered with the proof)

    def wrap_request(inner):
        def process_request(connection, request):
            why = gate.why_not(request.headers)
            if why is not None:
                log.warning("viewer: refused %s: %s", request.path.partition("?")[0][:200], why)
                return connection.respond(http.HTTPStatus.FORBIDDEN,
                                          "Forbidden: open the replay viewer through the service's /viewer/\n")
            let_in.add(id(connection))
            return inner(connection, request) if inner is not None else None

        return process_request

    def process_response(connection, request, response):
        if id(connection) in let_in:
            let_in.discard(id(connection))
            challenge = request.headers.get(CHALLENGE_HEADER)
            response.headers[PROOF_HEADER] = prove(key, challenge)
        return None  # the response, amended in place

    class ProvingServe(original):  # type: ignore[misc, valid-type]
        def __init__(self, *args, **kwargs):
            if kwargs.get("process_response") is not None:
                raise RuntimeError("viser now sets process_response itself: answering_challenges needs a look")
            kwargs = {**kwargs, "process_request": wrap_request(kwargs.get("process_request")),
                      "process_response": process_response}
            super().__init__(*args, **kwargs)

    with _SERVE_PATCH:
        ws_server.serve = ProvingServe
        try:
            yield
        finally:
            ws_server.serve = original
