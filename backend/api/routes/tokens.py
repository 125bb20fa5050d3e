"""API tokens and their scopes (``admin`` scope): listed, expired and revoked; people's links and browser
sessions are among them (``kind``)."""

from __future__ import annotations

from fastapi import APIRouter, Query, Response

from backend import models
from backend.api.deps import ADMIN, SessionDep, SettingsDep
from backend.api.params import IdPath
from backend.errors import responses
from backend.schemas.tokens import TokenCreate, TokenPublic
from backend.services import tokens

router = APIRouter(prefix="/tokens", tags=["tokens"])


def state(row: models.ApiToken) -> str:
    return "revoked" if row.revoked else "live" if tokens.live(row) else "expired"


def public(row: models.ApiToken, secret: str | None = None) -> TokenPublic:
    return TokenPublic(id=row.id, name=row.name, prefix=row.prefix, scopes=row.scopes, created_at=row.created_at,
                       kind=row.kind, person_id=row.person_id, person=None if row.person is None else row.person.name,
                       expires_at=row.expires_at, last_used_at=row.last_used_at, state=state(row), token=secret)


@router.post("", dependencies=[ADMIN], response_model=TokenPublic, status_code=201)
def create_token(db: SessionDep, settings: SettingsDep, body: TokenCreate) -> TokenPublic:
    """A new token with the given scopes (default ``read``); the secret is in this answer only. 403 while
    authentication is off: no token minted then may outlive it."""
    row, secret = tokens.mint(db, body.name, body.scopes, require_auth=settings.require_auth)
    return public(row, secret)


@router.get("", dependencies=[ADMIN], response_model=list[TokenPublic])
def list_tokens(db: SessionDep, all: bool = Query(False, description="also the expired and revoked ones")
                ) -> list[TokenPublic]:
    """Tokens, links and browser sessions (without secrets): the live ones, or ``all``."""
    return [public(r) for r in tokens.list_all(db) if all or tokens.live(r)]


@router.post("/{token_id}/expire", dependencies=[ADMIN], response_model=TokenPublic, responses=responses(404))
def expire_token(db: SessionDep, token_id: IdPath) -> TokenPublic:
    """End a token or link now (listed as expired)."""
    return public(tokens.expire(db, token_id))


@router.delete("/{token_id}", dependencies=[ADMIN], status_code=204, responses=responses(404))
def revoke_token(db: SessionDep, token_id: IdPath) -> Response:
    """Revoke a token."""
    tokens.revoke(db, token_id)
    return Response(status_code=204)
