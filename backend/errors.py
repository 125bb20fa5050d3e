"""Service errors: raised by the service layer, turned into 4xx/5xx JSON bodies by the app.

Body: ``{"error": {"code": ..., "message": ..., "file": ..., "field": ...}}`` — ``file`` and ``field``
name the uploaded file and the field at fault where there is one.
"""

from __future__ import annotations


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


class Unavailable(ServiceError):
    status = 503
    code = "unavailable"


class OutOfMemory(Unavailable):
    """A request the process had not the memory for right now (a ``MemoryError``): 503, retry later.

    Sizes from the network are bounded before they are allocated, so this is the last line: the client
    gets a clear answer instead of a 500 and the process goes on serving."""

    code = "out_of_memory"
