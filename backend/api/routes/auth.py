"""Who the caller is: the pages' sign-in checks a token here before storing it."""

from __future__ import annotations

from fastapi import APIRouter

from backend.api.deps import SettingsDep, TokenDep
from backend.schemas.tokens import WhoAmI
from backend.services import tokens

router = APIRouter(prefix="/auth", tags=["auth"])


@router.get("/whoami", response_model=WhoAmI)
def whoami(token: TokenDep, settings: SettingsDep) -> WhoAmI:
    """The token's name and scopes (401 for an unknown or revoked token). Without a token, only when
    authentication is off: an anonymous caller who may do everything."""
    if token is None:
        return WhoAmI(name="anonymous", scopes=sorted(tokens.SCOPES), auth_required=settings.require_auth)
    return WhoAmI(name=token.name, scopes=sorted(token.scopes), auth_required=settings.require_auth)
