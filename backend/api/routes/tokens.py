"""API tokens."""

from __future__ import annotations

from fastapi import APIRouter, Response

from backend.api.deps import SessionDep
from backend.schemas import TokenCreate, TokenPublic
from backend.services import tokens

router = APIRouter(prefix="/tokens", tags=["tokens"])


@router.post("", response_model=TokenPublic, status_code=201)
def create_token(db: SessionDep, body: TokenCreate) -> TokenPublic:
    """A new token; the secret is in this answer only."""
    row, secret = tokens.create(db, body.name)
    return TokenPublic(id=row.id, name=row.name, prefix=row.prefix, created_at=row.created_at, token=secret)


@router.get("", response_model=list[TokenPublic])
def list_tokens(db: SessionDep) -> list[TokenPublic]:
    """Tokens (without secrets)."""
    return [TokenPublic(id=r.id, name=r.name, prefix=r.prefix, created_at=r.created_at)
            for r in tokens.list_all(db) if not r.revoked]


@router.delete("/{token_id}", status_code=204)
def revoke_token(db: SessionDep, token_id: int) -> Response:
    """Revoke a token."""
    tokens.revoke(db, token_id)
    return Response(status_code=204)
