"""Dependencies as types: a route reads ``def f(db: SessionDep, rt: RuntimeDep)`` and declares the scope
it needs with ``dependencies=[READ]`` (or UPLOAD, TRAIN, DEPLOY, ROBOT, ADMIN)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session

from backend import models
from backend.errors import Unauthorized
from backend.runtime import Runtime
from backend.services import tokens
from backend.services.uploads import Limits
from backend.settings import Settings


async def get_runtime(request: Request) -> Runtime:  # async: no I/O, so no trip to the threadpool
    return request.app.state.runtime


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]


async def get_settings_dep(rt: RuntimeDep) -> Settings:
    return rt.settings


SettingsDep = Annotated[Settings, Depends(get_settings_dep)]


def get_db(rt: RuntimeDep) -> Iterator[Session]:
    with rt.sessions() as db:
        yield db


SessionDep = Annotated[Session, Depends(get_db)]

_bearer = HTTPBearer(auto_error=False, description="an API token: `Authorization: Bearer casog_...`")


def require_token(rt: RuntimeDep,
                  cred: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]) -> models.ApiToken | None:
    """The caller's token; required when ``CASOG_REQUIRE_AUTH`` (always outside development).

    It looks the token up in a database session of its own, opened only when a token is sent: a route
    that needs no other database work (the policy endpoint) then holds no request-wide session."""
    if cred is None:
        if rt.settings.require_auth:
            raise Unauthorized("this endpoint needs an API token (Authorization: Bearer ...)")
        return None
    with rt.sessions() as db:
        return tokens.authenticate(db, cred.credentials)  # its loaded columns stay readable after close


TokenDep = Annotated[models.ApiToken | None, Depends(require_token)]


class Scope:
    """The dependency a route declares: the caller's token must carry ``scope`` (or ``admin``) — 403
    otherwise, 401 without a token when authentication is required. Without authentication and without
    a token anything goes (development); a token that is presented is always checked."""

    def __init__(self, scope: str):
        if scope not in tokens.SCOPES:
            raise ValueError(f"unknown scope {scope!r}")
        self.scope = scope

    async def __call__(self, token: TokenDep) -> None:  # async: no I/O, so no trip to the threadpool
        if token is not None:
            tokens.require(token, self.scope)

    def __repr__(self) -> str:
        return f"Scope({self.scope!r})"


READ, UPLOAD, TRAIN, DEPLOY, ROBOT, ADMIN = (Depends(Scope(s)) for s in
                                             ("read", "upload", "train", "deploy", "robot", "admin"))


def get_limits(settings: SettingsDep) -> Limits:
    return Limits(settings.max_episode_bytes, settings.max_files_per_upload, settings.max_upload_bytes)


LimitsDep = Annotated[Limits, Depends(get_limits)]
