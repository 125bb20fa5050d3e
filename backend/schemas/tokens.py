"""API tokens and who a token is."""

from __future__ import annotations

import datetime as dt
from typing import Literal

from pydantic import (
    BaseModel,
    Field,
)

from backend.schemas.common import NO_CONTROL_CHARS

Scope = Literal["read", "upload", "train", "deploy", "robot", "admin"]


class TokenCreate(BaseModel):
    name: str = Field(min_length=1, max_length=100, pattern=NO_CONTROL_CHARS, examples=["bridge-lab-2"])
    scopes: list[Scope] = Field(["read"], min_length=1, examples=[["robot"], ["read", "upload"]],
                                description="read, upload, train, deploy, robot; admin = all and token management")


class TokenPublic(BaseModel):
    id: int
    name: str
    prefix: str
    scopes: list[str]
    created_at: dt.datetime
    kind: str = Field("token", description="token (a bearer token), link (a sign-in link, redeemed once) or "
                                           "session (a browser sign-in made from a link)")
    person_id: int | None = None
    person: str | None = Field(None, description="the person's name")
    expires_at: dt.datetime | None = None
    last_used_at: dt.datetime | None = None
    state: str = Field("live", description="live, expired or revoked (a redeemed link is revoked)")
    token: str | None = Field(None, description="the secret, shown only in the answer that creates it")


class WhoAmI(BaseModel):
    name: str = Field(description="the person's name, else the token's")
    scopes: list[str]
    auth_required: bool
    person_id: int | None = None
    role: str | None = None
    token_id: int | None = None
    kind: str | None = None
