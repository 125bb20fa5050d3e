"""People, their sign-in links and tokens."""

from __future__ import annotations

import datetime as dt
from typing import Literal

from pydantic import BaseModel, Field

from backend.schemas.common import NO_CONTROL_CHARS
from backend.schemas.tokens import TokenPublic

Role = Literal["volunteer", "reviewer", "trainer", "deployer", "robot", "admin"]

PersonName = Field(min_length=1, max_length=100, pattern=NO_CONTROL_CHARS, examples=["Dr. A. Lee"],
                   description="how every record the person makes names them (unique)")


class PersonCreate(BaseModel):
    name: str = PersonName
    role: Role = Field(examples=["volunteer"], description="volunteer, reviewer, trainer, deployer, robot, admin")


class PersonTokenCreate(BaseModel):
    name: str = Field(min_length=1, max_length=100, pattern=NO_CONTROL_CHARS, examples=["bridge-lab-2"])
    ttl_days: float | None = Field(None, gt=0, le=3650, description="expires after this many days (default never)")


class PersonPublic(BaseModel):
    id: int
    name: str
    role: str
    scopes: list[str]
    created_at: dt.datetime
    tokens: list[TokenPublic] = Field(description="the person's links, browser sessions and tokens, newest last")


class Invitation(BaseModel):
    person: PersonPublic
    link: TokenPublic | None = Field(description="the sign-in link's row; its secret is in `url` and `link.token` "
                                                 "(null for a robot: it gets API tokens)")
    url: str | None = Field(description="the sign-in link (path of this service: prefix it with its address); "
                                        "shown once, opened once")


class Redeem(BaseModel):
    link: str = Field(min_length=1, max_length=200, pattern=NO_CONTROL_CHARS,
                      description="the secret of a sign-in link (the part after #invite=)")


class SignedIn(BaseModel):
    token: str = Field(description="the browser session's bearer token")
    name: str
    role: str
    scopes: list[str]
    expires_at: dt.datetime | None


class SignedOut(BaseModel):
    revoked: int = Field(description="how many live tokens, sessions and links were revoked")


SIGNIN_PATH = "/ui/signin.html#invite="
"""Where a sign-in link points (the fragment never reaches a server log)."""
