"""API tokens: random secrets shown once; only their sha256 is stored. Each token carries scopes, and
every route under ``/api/v1`` requires one (``backend.api.deps.Scope``). A token may belong to a person
and may expire; a person's sign-in link is a row here too (``kind="link"``), never accepted as a bearer
token (``backend.services.people``)."""

from __future__ import annotations

import datetime as dt
import hashlib
import secrets
from typing import NamedTuple

from sqlalchemy import select
from sqlalchemy.orm import Session

from backend import models
from backend.errors import Forbidden, InvalidInput, NotFound, Unauthorized

PREFIX = "casog_"

SCOPES: dict[str, str] = {
    "read": "every GET: episodes, sessions, datasets, jobs, models, phantoms, statistics",
    "upload": "upload sessions, register phantoms, flag and annotate episodes",
    "train": "create and delete datasets, queue and cancel training jobs",
    "deploy": "choose the model the policy endpoint serves",
    "robot": "the robot bridge: open, drive and close policy sessions",
    "admin": "everything above, and managing tokens",
}
ADMIN = "admin"
DEFAULT_SCOPES = ("read",)


def check_scopes(scopes: list[str] | tuple[str, ...]) -> list[str]:
    unknown = sorted(set(scopes) - set(SCOPES))
    if unknown:
        raise InvalidInput(f"unknown scopes {unknown}; known: {sorted(SCOPES)}", field="scopes")
    if not scopes:
        raise InvalidInput("a token needs at least one scope", field="scopes")
    return sorted(set(scopes))


def allows(row: models.ApiToken, scope: str) -> bool:
    return scope in row.scopes or ADMIN in row.scopes


def require(row: models.ApiToken, scope: str) -> None:
    if not allows(row, scope):
        raise Forbidden(f"token {row.prefix}... ({row.name}) lacks the {scope!r} scope; it has {row.scopes}",
                        field="scopes")


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


class Minted(NamedTuple):
    """A new token: its row (the hash, never the secret) and the secret, shown once."""

    row: models.ApiToken
    secret: str


KINDS = ("token", "link", "session")


def create(db: Session, name: str, scopes: list[str] | tuple[str, ...] = DEFAULT_SCOPES,
           token: str | None = None, *, kind: str = "token", person_id: int | None = None,
           expires_at: dt.datetime | None = None, commit: bool = True) -> Minted:
    if kind not in KINDS:
        raise ValueError(f"unknown token kind {kind!r}")
    token = token or PREFIX + secrets.token_urlsafe(32)
    row = models.ApiToken(name=name, token_hash=hash_token(token), prefix=token[:12], scopes=check_scopes(scopes),
                          kind=kind, person_id=person_id, expires_at=expires_at)
    db.add(row)
    if commit:
        db.commit()
    else:
        db.flush()
    return Minted(row, token)


def live(row: models.ApiToken, now: dt.datetime | None = None) -> bool:
    """Not revoked and not expired (a link is live until it is redeemed)."""
    now = now or dt.datetime.now(dt.UTC)
    return not row.revoked and (row.expires_at is None or row.expires_at > now)


def mint(db: Session, name: str, scopes: list[str] | tuple[str, ...], *, require_auth: bool) -> Minted:
    """A token asked for over HTTP (``POST /tokens``). Refused while authentication is off: the caller is
    then anyone who reaches the port, and the admin token they would mint would stay valid once
    authentication is turned on (docs/api.md, Security). ``casog serve`` prints a sign-in link instead."""
    if not require_auth:
        raise Forbidden("tokens are not minted while authentication is off (CASOG_REQUIRE_AUTH=false): an anonymous "
                        "caller's token would stay valid once it is on; turn authentication on first")
    return create(db, name, scopes)


def ensure(db: Session, name: str, token: str, scopes: tuple[str, ...] = (ADMIN,)) -> models.ApiToken:
    """Register ``token`` (e.g. ``CASOG_ADMIN_TOKEN``, scope ``admin``) unless it is registered."""
    row = db.scalar(select(models.ApiToken).where(models.ApiToken.token_hash == hash_token(token)))
    return row if row is not None else create(db, name, scopes, token).row


def authenticate(db: Session, token: str) -> models.ApiToken:
    """The live token (or browser session) with this secret; its person is loaded with it."""
    row = db.scalar(select(models.ApiToken).where(models.ApiToken.token_hash == hash_token(token),
                                                  models.ApiToken.revoked.is_(False)))
    if row is None:
        raise Unauthorized("unknown or revoked API token")
    if row.kind == "link":
        raise Unauthorized("this is a sign-in link, not an API token: open the link in a browser (it is redeemed "
                           "once, at POST /auth/redeem)")
    if not live(row):
        raise Unauthorized("this API token has expired: sign in again (ask an admin for a new sign-in link)")
    return row


def list_all(db: Session) -> list[models.ApiToken]:
    return list(db.scalars(select(models.ApiToken).order_by(models.ApiToken.id)))


def get(db: Session, token_id: int) -> models.ApiToken:
    row = db.get(models.ApiToken, token_id)
    if row is None:
        raise NotFound(f"token {token_id} not found")
    return row


def revoke(db: Session, token_id: int) -> models.ApiToken:
    row = get(db, token_id)
    row.revoked = True
    db.commit()
    return row


def expire(db: Session, token_id: int) -> models.ApiToken:
    """End a token or link now (it stays listed, as expired; revoking is for one that was leaked)."""
    row = get(db, token_id)
    now = dt.datetime.now(dt.UTC)
    if row.expires_at is None or row.expires_at > now:
        row.expires_at = now
    db.commit()
    return row
