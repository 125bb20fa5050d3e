"""Service errors: raised by the service layer, turned into 4xx/5xx JSON bodies by the app.

Body: ``{"error": {"code": ..., "message": ..., "file": ..., "field": ...}}`` — ``file`` and ``field``
name the uploaded file and the field at fault where there is one.
"""

from __future__ import annotations

import errno
import re
from pathlib import Path
from typing import Any


class ServiceError(Exception):
    status = 400
    code = "bad_request"

    def __init__(self, message: str, *, file: str | None = None, field: str | None = None):
        super().__init__(message)
        self.message = message
        self.file = file
        self.field = field

    def body(self) -> dict:
        err = {"code": self.code, "message": self.message}
        if self.file is not None:
            err["file"] = self.file
        if self.field is not None:
            err["field"] = self.field
        return {"error": err}


class InvalidInput(ServiceError):
    status = 422
    code = "invalid"


class NotFound(ServiceError):
    status = 404
    code = "not_found"


class Conflict(ServiceError):
    status = 409
    code = "conflict"


class TooLarge(ServiceError):
    status = 413
    code = "too_large"


class Unauthorized(ServiceError):
    status = 401
    code = "unauthorized"


class Forbidden(ServiceError):
    status = 403
    code = "forbidden"


class NotInstalled(ServiceError):
    """A feature whose optional packages this server lacks (e.g. the ``interchange`` extra): 501."""

    status = 501
    code = "not_installed"


class Unavailable(ServiceError):
    status = 503
    code = "unavailable"


class OutOfMemory(Unavailable):
    """A request the process had not the memory for right now (a ``MemoryError``): 503, retry later.

    Sizes from the network are bounded before they are allocated, so this is the last line: the client
    gets a clear answer instead of a 500 and the process goes on serving."""

    code = "out_of_memory"


class InsufficientStorage(ServiceError):
    """The server's disk (or its quota) is full: 507. Nothing of the request was kept — blobs are written
    to a temporary name and moved into place only when whole, and the database transaction rolls back —
    so the client can send the same request again once space has been freed."""

    status = 507
    code = "insufficient_storage"


DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)})
DISK_FULL_MESSAGE = ("the server's disk is full: nothing of this request was stored. Free space where the "
                     "service keeps its data (CASOG_DATA_DIR, the database) and send it again")


def disk_full(exc: BaseException | None) -> bool:
    """Whether ``exc`` (or what it was raised from) says the disk is full: an ``OSError`` with ENOSPC or
    EDQUOT, SQLite's "database or disk is full", PostgreSQL's disk_full (SQLSTATE 53100)."""
    seen = 0
    while exc is not None and seen < 8:
        if isinstance(exc, OSError) and exc.errno in DISK_FULL_ERRNOS:
            return True
        orig = getattr(exc, "orig", None)  # SQLAlchemy's DBAPIError wraps the driver's error
        for e in (exc, orig):
            if e is None:
                continue
            if getattr(e, "sqlstate", None) == "53100" or getattr(e, "pgcode", None) == "53100":
                return True
            if type(e).__name__ == "OperationalError" and "database or disk is full" in str(e):
                return True
        exc = exc.__cause__ or exc.__context__
        seen += 1
    return False


# ----------------------------------------------------------------------------- no server path in a body
SERVER_PATH = "<server path>"
_PATH_END = r"""[\s'"`)\]},;:]"""


def server_roots(data_dir: Path) -> tuple[str, ...]:
    """The folders whose paths an error body must not show: the data folder (as configured, absolute and
    resolved), the system's temporary folder (uploads spool there) and the working directory; longest
    first, absolute forms only (``/`` itself is never one)."""
    import os
    import tempfile

    roots = set()
    for d in (data_dir, Path(tempfile.gettempdir()), Path.cwd()):
        for form in (str(d), os.path.abspath(d), str(Path(d).resolve())):
            form = form.rstrip("/")
            if form.startswith("/") and len(form) > 1:  # absolute only: "data" is also a word
                roots.add(form)
    return tuple(sorted(roots, key=len, reverse=True))


def scrub_paths(value: Any, roots: tuple[str, ...]) -> Any:
    """``value`` (an error body: dicts, lists, strings) with every path under one of ``roots`` replaced by
    :data:`SERVER_PATH` — what a library put in an exception's text (h5py, pyarrow, numpy and the OS name
    the file they failed on) never tells the client where the server keeps its files."""
    if isinstance(value, str):
        if not roots or not any(r in value for r in roots):
            return value
        pattern = "|".join(re.escape(r) for r in roots)
        return re.sub(rf"(?:{pattern})(?:/(?:(?!{_PATH_END}).)*)?(?={_PATH_END}|$)", SERVER_PATH, value)
    if isinstance(value, dict):
        return {k: scrub_paths(v, roots) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [scrub_paths(v, roots) for v in value]
    return value


# ----------------------------------------------------------------------------- the OpenAPI side
ERROR_DESCRIPTIONS = {
    400: "the Host header names a site this service does not answer to (DNS-rebinding guard)",
    401: "no API token, or an unknown or revoked one",
    403: "the token lacks the scope, or a cross-site request (foreign Origin)",
    404: "not found",
    409: "conflicts with the resource's state",
    413: "the request (or what it unpacks to) exceeds a size limit",
    422: "invalid input: the body names the field (and the file) at fault",
    501: "this server lacks the optional packages the request needs (the message says which extra)",
    503: "unavailable now (nothing deployed, or not the memory for this request): retry later",
    507: "the server's disk is full: nothing was stored; retry once space is freed",
}

EVERY_ROUTE = (400, 413, 503, 507)
"""What any route can answer, from the middleware (Host check, body limit) and the MemoryError and
full-disk handlers."""
API_ROUTE = (*EVERY_ROUTE, 401, 403, 422)
"""What any route under ``/api/v1`` can answer besides: authentication, scopes, validation."""


def responses(*codes: int, descriptions: dict[int, str] | None = None) -> dict[int | str, dict]:
    """OpenAPI ``responses`` for error codes, each with the error body: ``responses(404, 409)``, with a
    route's own wording where it helps (``descriptions={503: "no model deployed"}``). The app declares
    :data:`API_ROUTE` once on the API router; each route adds the codes of its own."""
    from backend.schemas.common import ErrorBody

    descriptions = descriptions or {}
    return {c: {"model": ErrorBody, "description": descriptions.get(c, ERROR_DESCRIPTIONS[c])} for c in codes}
