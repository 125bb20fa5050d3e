"""People: who signs in, with which role, and who made each record.

An admin invites a person (a name and a role) and hands them a **sign-in link**, as JupyterHub and Grafana
invitations work: no password. The link is a random secret shown once, stored as its sha256
(``api_tokens`` row of ``kind="link"``), that expires (``CASOG_SIGNIN_LINK_TTL_S``) and is redeemed
**once**: the sign-in page trades it at ``POST /auth/redeem`` for a browser session (``kind="session"``,
``CASOG_PERSON_SESSION_TTL_S``). A leaked link that was already opened is worth nothing; one that was not
is revoked from the People page or ``casog token revoke``. Robots and scripts get plain API tokens
(``kind="token"``) of their person; a robot's policy sessions stay bound to the token that opened them.

:func:`who` is the one rule for "who did this": the person's name when the token has a person, else the
token's name, else ``no token (authentication off)``.
"""

from __future__ import annotations

import datetime as dt
from typing import NamedTuple

from sqlalchemy import select
from sqlalchemy.orm import Session

from backend import models
from backend.errors import Conflict, InvalidInput, NotFound, Unauthorized
from backend.services import tokens

ROLES: dict[str, tuple[str, ...]] = {
    "volunteer": ("read", "upload"),
    "reviewer": ("read", "upload"),
    "trainer": ("read", "upload", "train"),
    "deployer": ("read", "upload", "train", "deploy"),
    "robot": ("robot",),
    "admin": ("admin",),
}
"""Each role's scopes (``tokens.SCOPES``). Volunteer and reviewer hold the same scopes today (flagging and
annotating episodes is under ``upload``); the role says what the person is there for."""

NO_TOKEN = "no token (authentication off)"
"""Who made a record when no token was sent (development with authentication off)."""


class Who(NamedTuple):
    """Who made a record: a name to show, and the person's and the token's ids (None where there is none)."""

    name: str
    person_id: int | None = None
    token_id: int | None = None


def who(token: models.ApiToken | None) -> Who:
    """The caller behind ``token`` (its person loaded with it: ``tokens.authenticate``)."""
    if token is None:
        return Who(NO_TOKEN)
    person = token.person
    return Who(person.name if person is not None else token.name, token.person_id, token.id)


def check_role(role: str) -> tuple[str, ...]:
    if role not in ROLES:
        raise InvalidInput(f"unknown role {role!r}; known: {', '.join(ROLES)}", field="role")
    return ROLES[role]


def _in(seconds: float) -> dt.datetime:
    return dt.datetime.now(dt.UTC) + dt.timedelta(seconds=seconds)


def get(db: Session, person_id: int) -> models.Person:
    row = db.get(models.Person, person_id)
    if row is None:
        raise NotFound(f"person {person_id} not found")
    return row


def by_name(db: Session, name: str) -> models.Person:
    row = db.scalar(select(models.Person).where(models.Person.name == name))
    if row is None:
        raise NotFound(f"no person named {name!r}", field="name")
    return row


def list_all(db: Session) -> list[models.Person]:
    return list(db.scalars(select(models.Person).order_by(models.Person.id)))


def tokens_of(db: Session, person_id: int | None = None) -> list[models.ApiToken]:
    q = select(models.ApiToken).order_by(models.ApiToken.id)
    if person_id is not None:
        q = q.where(models.ApiToken.person_id == person_id)
    return list(db.scalars(q))


class Invited(NamedTuple):
    person: models.Person
    link: tokens.Minted | None
    """None for a robot: robots get API tokens (:func:`new_token`), never a browser sign-in."""


def add(db: Session, name: str, role: str) -> models.Person:
    """A new person, not yet committed (409 when the name is taken: names are what records show)."""
    check_role(role)
    name = name.strip()
    if not name:
        raise InvalidInput("a person needs a name", field="name")
    if db.scalar(select(models.Person.id).where(models.Person.name == name)) is not None:
        raise Conflict(f"a person named {name!r} exists already: send them a new link instead", field="name")
    person = models.Person(name=name, role=role)
    db.add(person)
    db.flush()
    return person


def invite(db: Session, name: str, role: str, link_ttl_s: float) -> Invited:
    """A new person and their first sign-in link (none for a robot)."""
    person = add(db, name, role)
    link = None if role == "robot" else _link(db, person, link_ttl_s)
    db.commit()
    return Invited(person, link)


def _link(db: Session, person: models.Person, ttl_s: float) -> tokens.Minted:
    return tokens.create(db, f"{person.name} (sign-in link)", ROLES[person.role], kind="link", person_id=person.id,
                         expires_at=_in(ttl_s), commit=False)


def new_link(db: Session, person_id: int, ttl_s: float) -> tokens.Minted:
    """Another sign-in link for a person (the earlier ones stay valid until used, expired or revoked)."""
    person = get(db, person_id)
    if person.role == "robot":
        raise InvalidInput(f"{person.name} is a robot: robots get API tokens (POST /people/{person.id}/tokens), not "
                           "sign-in links", field="role")
    minted = _link(db, person, ttl_s)
    db.commit()
    return minted


def new_token(db: Session, person_id: int, name: str, ttl_s: float | None = None) -> tokens.Minted:
    """An API token of a person's role, for a script or a robot bridge (sent as a bearer token)."""
    person = get(db, person_id)
    name = name.strip()
    if not name:
        raise InvalidInput("a token needs a name", field="name")
    return tokens.create(db, name, ROLES[person.role], person_id=person.id,
                         expires_at=None if ttl_s is None else _in(ttl_s))


def redeem(db: Session, secret: str, session_ttl_s: float) -> tokens.Minted:
    """Trade a live sign-in link for a browser session of its person; the link is used up."""
    row = db.scalar(select(models.ApiToken).where(models.ApiToken.token_hash == tokens.hash_token(secret))
                    .with_for_update(of=models.ApiToken))
    if row is None or row.kind != "link" or row.person is None:
        raise Unauthorized("unknown sign-in link: ask an admin for a new one")
    if row.revoked:
        raise Unauthorized("this sign-in link was used or revoked: ask an admin for a new one (each link signs in "
                           "once)")
    if not tokens.live(row):
        raise Unauthorized("this sign-in link has expired: ask an admin for a new one")
    person = row.person
    row.revoked = True
    row.last_used_at = dt.datetime.now(dt.UTC)
    minted = tokens.create(db, f"{person.name} (browser)", ROLES[person.role], kind="session", person_id=person.id,
                           expires_at=_in(session_ttl_s), commit=False)
    db.commit()
    return minted


def sign_out_everywhere(db: Session, person_id: int) -> int:
    """Revoke every live token, session and link of a person; returns how many."""
    get(db, person_id)
    n = 0
    for row in tokens_of(db, person_id):
        if tokens.live(row):
            row.revoked = True
            n += 1
    db.commit()
    return n
