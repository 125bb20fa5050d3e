"""Demonstration sessions: upload metadata and the stored session."""

from __future__ import annotations

import datetime as dt

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
)

from backend.schemas.common import NO_CONTROL_CHARS, IsoDate, Key, Note, Public
from backend.schemas.operators import OperatorCreate, OperatorPublic


class SessionCreate(BaseModel):
    """Metadata of an uploaded demonstration session; operator and phantom default to the episodes'."""

    operator: OperatorCreate | None = None
    phantom_id: Key | None = Field(None, examples=["default"])
    date: IsoDate | None = Field(None, examples=["2024-03-01"])
    robot: str | None = Field(None, max_length=200, pattern=NO_CONTROL_CHARS, examples=["vascular robot v2"])
    device: str | None = Field(None, max_length=200, pattern=NO_CONTROL_CHARS, examples=["Terumo RF*GA35153M"])
    notes: Note | None = None
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "operator": {"anon_id": "volunteer-1", "display_name": "V1"}, "phantom_id": "default",
        "date": "2024-03-01", "robot": "bench robot", "device": "0.035in guidewire"}]})


class SessionPublic(Public):
    id: int
    kind: str
    content_hash: str
    operator: OperatorPublic
    phantom_id: str
    date: dt.date
    robot: str | None
    device: str | None
    notes: str | None
    episode_ids: list[int]
    created: bool = Field(description="false when this exact upload was already stored (idempotent)")
    uploaded_by: str | None = Field(None, description="who stored it: the person, else the token's name (null: "
                                                      "the service itself, or before revision 0012)")
