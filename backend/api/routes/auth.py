"""Who the caller is (the pages' sign-in checks a token here before storing it), redeeming a person's
sign-in link, and signing out everywhere."""

from __future__ import annotations

from fastapi import APIRouter, Response

from backend.api.deps import SessionDep, SettingsDep, TokenDep
from backend.errors import InvalidInput, responses
from backend.schemas.people import Redeem, SignedIn, SignedOut
from backend.schemas.tokens import WhoAmI
from backend.services import people, tokens

router = APIRouter(prefix="/auth", tags=["auth"])
public_router = APIRouter(prefix="/auth", tags=["auth"])
"""Routes that take no bearer token (mounted under ``/api/v1`` without ``require_token``)."""


@router.get("/whoami", response_model=WhoAmI)
def whoami(token: TokenDep, settings: SettingsDep) -> WhoAmI:
    """The caller: the person's name and role (else the token's name) and the scopes (401 for an unknown,
    revoked or expired token). Without a token, only when authentication is off: an anonymous caller who
    may do everything."""
    if token is None:
        return WhoAmI(name="anonymous", scopes=sorted(tokens.SCOPES), auth_required=settings.require_auth)
    return WhoAmI(name=people.who(token).name, scopes=sorted(token.scopes), auth_required=settings.require_auth,
                  person_id=token.person_id, role=None if token.person is None else token.person.role,
                  token_id=token.id, kind=token.kind)


@router.post("/sign-out-everywhere", response_model=SignedOut, responses=responses(422))
def sign_out_everywhere(db: SessionDep, token: TokenDep) -> SignedOut:
    """Revoke every live link, browser session and token of the caller's person (this one too)."""
    if token is None or token.person_id is None:
        raise InvalidInput("only a person signs out everywhere: this token belongs to no person (revoke it "
                           "with DELETE /tokens/{id})", field="token")
    return SignedOut(revoked=people.sign_out_everywhere(db, token.person_id))


@router.post("/sign-out", status_code=204)
def sign_out(db: SessionDep, token: TokenDep) -> Response:
    """End this browser session (a session made from a sign-in link is revoked; an API token, which a
    script or another tab may still use, is left as it is: revoke it on the People page)."""
    if token is not None and token.kind == "session":
        tokens.revoke(db, token.id)
    return Response(status_code=204)


@public_router.post("/redeem", response_model=SignedIn, responses=responses(401))
def redeem(db: SessionDep, settings: SettingsDep, body: Redeem) -> SignedIn:
    """Trade a person's sign-in link (once, before it expires) for a browser session token. Needs no token:
    the link is the credential."""
    row, secret = people.redeem(db, body.link, settings.person_session_ttl_s)
    return SignedIn(token=secret, name=row.person.name, role=row.person.role, scopes=sorted(row.scopes),
                    expires_at=row.expires_at)
