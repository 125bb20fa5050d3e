"""People (``admin`` scope): invite one with a role and a sign-in link, more links, tokens for their robots
and scripts, sign them out everywhere."""

from __future__ import annotations

from fastapi import APIRouter

from backend import models
from backend.api.deps import ADMIN, SessionDep, SettingsDep
from backend.api.params import IdPath
from backend.api.routes.tokens import public as token_public
from backend.errors import responses
from backend.schemas.people import (
    SIGNIN_PATH,
    Invitation,
    PersonCreate,
    PersonPublic,
    PersonTokenCreate,
    SignedOut,
)
from backend.schemas.tokens import TokenPublic
from backend.services import people

router = APIRouter(prefix="/people", tags=["people"])


def public(db: SessionDep, row: models.Person) -> PersonPublic:
    return PersonPublic(id=row.id, name=row.name, role=row.role, scopes=list(people.ROLES[row.role]),
                        created_at=row.created_at, tokens=[token_public(t) for t in people.tokens_of(db, row.id)])


def invitation(db: SessionDep, person: models.Person, link: people.tokens.Minted | None) -> Invitation:
    if link is None:
        return Invitation(person=public(db, person), link=None, url=None)
    return Invitation(person=public(db, person), link=token_public(link.row, link.secret),
                      url=SIGNIN_PATH + link.secret)


@router.get("", dependencies=[ADMIN], response_model=list[PersonPublic])
def list_people(db: SessionDep) -> list[PersonPublic]:
    """Everyone invited, with their links, sessions and tokens (no secrets)."""
    return [public(db, p) for p in people.list_all(db)]


@router.post("", dependencies=[ADMIN], response_model=Invitation, status_code=201, responses=responses(409))
def invite(db: SessionDep, settings: SettingsDep, body: PersonCreate) -> Invitation:
    """Invite a person: their row and a sign-in link, shown in this answer only (it expires after
    ``CASOG_SIGNIN_LINK_TTL_S`` and signs in once); a robot gets no link (make it API tokens)."""
    person, link = people.invite(db, body.name, body.role, settings.signin_link_ttl_s)
    return invitation(db, person, link)


@router.get("/{person_id}", dependencies=[ADMIN], response_model=PersonPublic, responses=responses(404))
def get_person(db: SessionDep, person_id: IdPath) -> PersonPublic:
    """One person, with their links, sessions and tokens."""
    return public(db, people.get(db, person_id))


@router.post("/{person_id}/links", dependencies=[ADMIN], response_model=Invitation, status_code=201,
             responses=responses(404, 422))
def new_link(db: SessionDep, settings: SettingsDep, person_id: IdPath) -> Invitation:
    """Another sign-in link for the person (shown once)."""
    link = people.new_link(db, person_id, settings.signin_link_ttl_s)
    return invitation(db, people.get(db, person_id), link)


@router.post("/{person_id}/tokens", dependencies=[ADMIN], response_model=TokenPublic, status_code=201,
             responses=responses(404))
def new_token(db: SessionDep, person_id: IdPath, body: PersonTokenCreate) -> TokenPublic:
    """An API token of the person's role, for a robot bridge or a script (the secret is in this answer only)."""
    row, secret = people.new_token(db, person_id, body.name, None if body.ttl_days is None else body.ttl_days * 86400)
    return token_public(row, secret)


@router.post("/{person_id}/sign-out", dependencies=[ADMIN], response_model=SignedOut, responses=responses(404))
def sign_out(db: SessionDep, person_id: IdPath) -> SignedOut:
    """Sign the person out everywhere: revoke all their live links, sessions and tokens."""
    return SignedOut(revoked=people.sign_out_everywhere(db, person_id))
