"""Shared field types and bodies: bounded ids and counts, names and notes, pages, the error body."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any, Generic, TypeVar

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
)

T = TypeVar("T")


MAX_ID = 2**31 - 1
"""Every integer id (and step index, seed, count) is stored in a 32-bit ``INTEGER`` column."""


NO_CONTROL_CHARS = r"^[^\x00-\x1f\x7f-\x9f]*$"
"""Names and filters that reach a header or a SQL comparison carry no control characters (CR, LF, NUL:
PostgreSQL refuses NUL in text)."""


def _not_bool(v: Any) -> Any:
    if isinstance(v, bool):  # pydantic would take false as 0
        raise ValueError("expected an integer, not a boolean")
    return v


NotBool = BeforeValidator(_not_bool)


RowId = Annotated[int, NotBool, Field(ge=1, le=MAX_ID, description="a row id, 1 to 2^31-1")]


Count = Annotated[int, NotBool, Field(ge=0, le=MAX_ID)]


Name = Annotated[str, Field(min_length=1, max_length=200, pattern=NO_CONTROL_CHARS)]


FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]


NO_NUL = r"^[^\x00]*$"


Note = Annotated[str, Field(max_length=10_000, pattern=NO_NUL, description="free text (no NUL)")]


KEY_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]*$"
"""String ids that also name files (a phantom's ``phantoms/<id>.json`` in an export): no separators."""


Key = Annotated[str, Field(min_length=1, max_length=100, pattern=KEY_PATTERN)]


def _iso_date(v: Any) -> Any:
    if isinstance(v, dt.date) or (isinstance(v, str) and len(v) == 10 and v[4] == v[7] == "-"):
        return v
    raise ValueError("expected a date as YYYY-MM-DD")  # pydantic would take 0 as 1970-01-01


IsoDate = Annotated[dt.date, BeforeValidator(_iso_date)]


class Public(BaseModel):
    model_config = ConfigDict(from_attributes=True)


class Page(BaseModel, Generic[T]):
    items: list[T]
    total: int
    limit: int
    offset: int


class ErrorDetail(BaseModel):
    code: str
    message: str
    file: str | None = None
    field: str | None = None


class ErrorBody(BaseModel):
    error: ErrorDetail
    model_config = ConfigDict(json_schema_extra={"examples": [{"error": {
        "code": "invalid", "message": "expected shape (41,), got (40,)", "file": "ep0003.npz",
        "field": "rewards"}}]})
