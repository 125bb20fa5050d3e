"""API tokens: random secrets shown once; only their sha256 is stored."""

from __future__ import annotations

import hashlib
import secrets

from sqlalchemy import select
from sqlalchemy.orm import Session

from backend import models
from backend.errors import NotFound, Unauthorized

PREFIX = "casog_"


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def create(db: Session, name: str, token: str | None = None) -> tuple[models.ApiToken, str]:
    token = token or PREFIX + secrets.token_urlsafe(32)
    row = models.ApiToken(name=name, token_hash=hash_token(token), prefix=token[:12])
    db.add(row)
    db.commit()
    return row, token


def ensure(db: Session, name: str, token: str) -> models.ApiToken:
    """Register ``token`` (e.g. ``CASOG_ADMIN_TOKEN``) unless it is registered."""
    row = db.scalar(select(models.ApiToken).where(models.ApiToken.token_hash == hash_token(token)))
    return row if row is not None else create(db, name, token)[0]


def authenticate(db: Session, token: str) -> models.ApiToken:
    row = db.scalar(select(models.ApiToken).where(models.ApiToken.token_hash == hash_token(token),
                                                  models.ApiToken.revoked.is_(False)))
    if row is None:
        raise Unauthorized("unknown or revoked API token")
    return row


def list_all(db: Session) -> list[models.ApiToken]:
    return list(db.scalars(select(models.ApiToken).order_by(models.ApiToken.id)))


def revoke(db: Session, token_id: int) -> None:
    row = db.get(models.ApiToken, token_id)
    if row is None:
        raise NotFound(f"token {token_id} not found")
    row.revoked = True
    db.commit()
