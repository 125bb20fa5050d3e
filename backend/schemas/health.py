"""Probes."""

from __future__ import annotations

from typing import Any

from pydantic import (
    BaseModel,
)


class Health(BaseModel):
    status: str
    checks: dict[str, Any] = {}
