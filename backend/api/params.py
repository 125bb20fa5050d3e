"""What crosses the HTTP edge in a path, a query or a header, bounded once here and used by every router.

Every integer id column is a 32-bit ``INTEGER`` (``migrations/``), so an id is ``1 ≤ id ≤ 2^31 − 1``
(:data:`backend.schemas.common.MAX_ID`): a larger one would overflow SQLite's driver or PostgreSQL's column
before it could be looked up. Pages are ``offset ≥ 0`` and ``1 ≤ limit ≤`` :data:`MAX_PAGE`. A route reads
``def get_job(db: SessionDep, job_id: IdPath)`` and FastAPI answers anything out of range with a 422
that names the parameter — and the bounds appear in the OpenAPI schema.
"""

from __future__ import annotations

import os
import re
import unicodedata
from typing import Annotated
from urllib.parse import quote

from fastapi import Path, Query

from backend.schemas.common import MAX_ID, NO_CONTROL_CHARS, Key
from backend.schemas.models import MAX_DEPLOYMENT_PHANTOMS

MAX_PAGE = 1000
"""The most rows one page answers (``limit``)."""

IdPath = Annotated[int, Path(ge=1, le=MAX_ID, description="a row id, 1 to 2^31-1")]
IdQuery = Annotated[int, Query(ge=1, le=MAX_ID, description="a row id, 1 to 2^31-1")]
OptionalIdQuery = Annotated[int | None, Query(ge=1, le=MAX_ID, description="a row id, 1 to 2^31-1")]
StepPath = Annotated[int, Path(ge=0, le=MAX_ID, description="a step index t, from 0")]
Offset = Annotated[int, Query(ge=0, le=MAX_ID, description="rows to skip")]
Limit = Annotated[int, Query(ge=1, le=MAX_PAGE, description=f"rows per page, 1 to {MAX_PAGE}")]
OptionalCountQuery = Annotated[int | None, Query(ge=0, le=MAX_ID)]
TextQuery = Annotated[str | None, Query(min_length=1, max_length=200, pattern=NO_CONTROL_CHARS)]
"""A string filter compared with a column: no control characters (PostgreSQL refuses NUL) and no longer
than the longest such column."""
KeyPath = Annotated[str, Path(min_length=1, max_length=100, pattern=NO_CONTROL_CHARS,
                              description="a string id (phantom, policy session)")]

PhantomsQuery = Annotated[list[Key] | None, Query(
    max_length=MAX_DEPLOYMENT_PHANTOMS,
    description="judge the deployment gate for a deployment to these registered phantoms (repeat the parameter: "
                "?phantoms=a&phantoms=b) instead of each model's default (its dataset's phantoms)")]

_UNSAFE_FALLBACK = re.compile(r'[^A-Za-z0-9._ ()+,=@-]')
_PATH_OR_CONTROL = re.compile(r'[\x00-\x1f\x7f-\x9f/\\]')


def content_disposition(filename: str, disposition: str = "attachment") -> str:
    """A ``Content-Disposition`` header value for ``filename`` that cannot be broken by it (RFC 6266).

    ``filename=`` carries an ASCII fallback (accents dropped, anything outside a small safe set — quotes,
    backslashes, separators, control characters — replaced by ``_``) for old clients, and
    ``filename*=UTF-8''...`` (RFC 5987) the exact name, percent-encoded, for every current browser."""
    exact = _PATH_OR_CONTROL.sub("_", filename)  # a name, never a path, even in filename*
    stem, ext = os.path.splitext(exact)
    stem, ext = _ascii(stem), _ascii(ext)
    if not stem.strip("_ ."):
        stem = "download"
    return f"{disposition}; filename=\"{stem}{ext}\"; filename*=UTF-8''{quote(exact, safe='')}"


def _ascii(text: str) -> str:
    plain = unicodedata.normalize("NFKD", text).encode("ascii", "ignore").decode("ascii")
    return _UNSAFE_FALLBACK.sub("_", plain)


def allowed_methods(openapi_paths: dict, path: str) -> str:
    """The ``Allow`` header of a 405: the methods of every route of this path (several routes share one),
    read from the app's OpenAPI paths (templates such as ``/api/v1/datasets/{dataset_id}``). A literal path
    (``/api/v1/phantoms/from-mask``) is its own routes' alone: a templated path beside it
    (``/api/v1/phantoms/{phantom_id}``) lends it none of its methods."""
    methods: set[str] = set()
    literal = openapi_paths.get(path)
    for template, ops in ({path: literal} if literal else openapi_paths).items():
        if re.fullmatch(re.sub(r"\\\{[^}]+\\\}", "[^/]+", re.escape(template)), path):
            methods |= {m.upper() for m in ops if m in ("get", "put", "post", "delete", "patch", "head", "options")}
    return ", ".join(sorted(methods))
