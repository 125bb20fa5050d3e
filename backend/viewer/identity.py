"""One deployment, one viewer: the challenge by which the proxy knows it talks to *its own* viewer, not
another deployment's that happens to hold the port — both sides of it.

Every request the proxy (or :func:`probe`) sends upstream carries a fresh challenge in ``CHALLENGE_HEADER``;
the viewer answers each with ``HMAC(instance key, challenge)`` in ``PROOF_HEADER`` (:func:`answering_challenges`,
around viser's start); an answer without a valid proof is refused (502 ``viewer_mismatch``,
:func:`mismatch_message`). The key (:func:`instance_key`) is what the processes of one deployment share and
another deployment does not.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import secrets
import threading
from collections.abc import Iterator
from pathlib import Path

from backend.settings import Settings
from backend.viewer.tickets import mac, secret_key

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
    return mac(key, f"viewer-proof.{challenge}")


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


def mismatch_message(upstream: str) -> str:
    return (f"the replay viewer at {upstream} is not this deployment's (it cannot prove this service's viewer "
            "key): another instance's viewer may hold the port — restart this one's (casog viewer) or set "
            "CASOG_VIEWER_PORT / CASOG_VIEWER_UPSTREAM")


# ---- the viewer's side --------------------------------------------------------------------------------------

_SERVE_PATCH = threading.Lock()


@contextlib.contextmanager
def answering_challenges(key: bytes) -> Iterator[None]:
    """While a viser server starts inside: its websockets server answers the proxy's challenge header
    with ``prove(key, challenge)`` on every response (page, assets and the websocket upgrade).

    viser offers no hook for response headers, so this lends it a ``websockets.asyncio.server.serve``
    with ``process_response`` set — a private corner of viser 1.x (it calls that function by its module
    path); tests/backend/test_instances.py fails if an upgrade goes around it."""
    import websockets.asyncio.server as ws_server

    original = ws_server.serve

    def process_response(connection, request, response):
        challenge = request.headers.get(CHALLENGE_HEADER)
        if challenge:
            response.headers[PROOF_HEADER] = prove(key, challenge)
        return None  # the response, amended in place

    class ProvingServe(original):  # type: ignore[misc, valid-type]
        def __init__(self, *args, **kwargs):
            if kwargs.get("process_response") is not None:
                raise RuntimeError("viser now sets process_response itself: answering_challenges needs a look")
            super().__init__(*args, **{**kwargs, "process_response": process_response})

    with _SERVE_PATCH:
        ws_server.serve = ProvingServe
        try:
            yield
        finally:
            ws_server.serve = original
