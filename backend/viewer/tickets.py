"""Who may open the replay viewer: HMAC-signed tickets and cookies, each ticket opened once, and never in
the access log.

1. ``GET /api/v1/viewer/link?episode_id=N`` (scope ``read``) mints a **ticket**: an HMAC-signed
   ``kind.expiry.token-id.nonce``, valid ``CASOG_VIEWER_TICKET_TTL_S``.
2. Opening it, the proxy (``backend.viewer.proxy``) checks it (:func:`authorize`) and sets a **cookie**: a
   signed value of the same form and another kind, valid ``CASOG_VIEWER_COOKIE_TTL_S``.
3. Each check also asks the database that the token it was issued to is still live and may read (a
   revoked token's cookie stops working), and a ticket must not have been opened before: its nonce is
   recorded in ``used_viewer_tickets``, shared by every API process (:func:`redeem`).

:func:`keep_tickets_out_of_access_logs` blanks ``ticket=`` in uvicorn's access log.

The key is ``CASOG_VIEWER_SECRET``, else a random one kept in ``DATA_DIR/viewer.key`` (:func:`secret_key`);
the viewer's identity key (``backend.viewer.identity``) is derived from it too.
"""

from __future__ import annotations

import base64
import datetime as dt
import functools
import hashlib
import hmac
import logging
import re
import secrets
import time
from dataclasses import dataclass, field

from backend import models
from backend.runtime import Runtime
from backend.services import tokens
from backend.settings import Settings

TICKET, SESSION = "t", "c"  # the two kinds of signed value: a link's ticket, a browser's cookie


@dataclass(frozen=True)
class Grant:
    """Whom a valid ticket or cookie was issued to (``token_id`` None: no token, authentication off)."""

    token_id: int | None
    expires: int
    nonce: str = field(default="", compare=False)


def secret_key(settings: Settings) -> bytes:
    """``CASOG_VIEWER_SECRET``, else a random key kept as ``viewer.key`` in the storage (``data_dir/viewer.key``
    on the local disk, mode 0600; the object store's, shared by API processes on other hosts), made once
    by whichever process comes first (a conditional put)."""
    if settings.viewer_secret is not None:
        return hashlib.sha256(settings.viewer_secret.get_secret_value().encode()).digest()
    return _stored_key(settings.resolved_storage_url)


@functools.lru_cache(maxsize=16)
def _stored_key(storage_url: str) -> bytes:
    from backend.storage import open_storage

    store = open_storage(storage_url)
    store.put_if_absent("viewer.key", secrets.token_hex(32).encode())  # another process may have made it first
    return bytes.fromhex(store.get("viewer.key").decode().strip())


def mac(key: bytes, payload: str) -> str:
    """HMAC-SHA256 of ``payload``, URL-safe base64 without padding."""
    digest = hmac.new(key, payload.encode(), hashlib.sha256).digest()
    return base64.urlsafe_b64encode(digest).rstrip(b"=").decode()


def sign(key: bytes, kind: str, token_id: int | None, ttl_s: float, now: float | None = None) -> str:
    """A signed, URL-safe ``kind.expiry.token.nonce.mac``."""
    expires = int((time.time() if now is None else now) + ttl_s)
    payload = f"{kind}.{expires}.{'-' if token_id is None else token_id}.{secrets.token_hex(8)}"
    return f"{payload}.{mac(key, payload)}"


def verify(key: bytes, value: str, kind: str, now: float | None = None) -> Grant | None:
    """The grant of a signed value of this ``kind`` that is intact and not expired, else None."""
    parts = value.split(".")
    if len(parts) != 5:
        return None
    payload, sent = ".".join(parts[:4]), parts[4]
    if not hmac.compare_digest(mac(key, payload), sent):
        return None
    k, expires, token, nonce = parts[:4]
    if k != kind or not expires.isdigit() or not (token == "-" or token.isdigit()):
        return None
    if int(expires) <= (time.time() if now is None else now):
        return None
    return Grant(None if token == "-" else int(token), int(expires), nonce)


def issue_ticket(settings: Settings, token: models.ApiToken | None) -> str:
    return sign(secret_key(settings), TICKET, None if token is None else token.id, settings.viewer_ticket_ttl_s)


def issue_cookie(settings: Settings, grant: Grant) -> str:
    """The cookie's value for the holder of an opened ticket: the same token, valid ``viewer_cookie_ttl_s``."""
    return sign(secret_key(settings), SESSION, grant.token_id, settings.viewer_cookie_ttl_s)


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
            if row is None or row.kind == "link" or not tokens.live(row) or not tokens.allows(row, "read"):
                return None
    if kind == TICKET and not redeem(rt, grant):
        return None
    return grant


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
