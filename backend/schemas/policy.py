"""The robot bridge's policy endpoint: sessions, observations, answers."""

from __future__ import annotations

import datetime as dt
from typing import Literal

from pydantic import (
    BaseModel,
    Field,
)

from backend.schemas.common import NO_CONTROL_CHARS, Key, Note
from backend.schemas.models import Selection
from backend.schemas.phantoms import Coordinate


class PolicySessionCreate(BaseModel):
    phantom_id: Key | None = Field(None, examples=["default"])
    target: tuple[Coordinate, Coordinate] | None = Field(
        None, examples=[[33.5, 30.8]],
        description="where the delivery goes, [x, y] px on the phantom (it snaps to the nearest centreline node; "
                    "GET /phantoms/{id}/targets lists the candidates); omitted: the phantom's own target. A model "
                    "with observation 'target' sees it marked on every step; a 'paper' model ignores it")
    robot: str | None = Field(None, max_length=200, pattern=NO_CONTROL_CHARS, examples=["bench robot"])
    notes: Note | None = None


class PolicySessionPublic(BaseModel):
    id: str
    status: str
    n_steps: int
    model_id: int | None = Field(description="the model serving at the time of the answer")
    created_at: dt.datetime
    phantom_id: str | None = None
    target: tuple[float, float] | None = Field(None, description="the target used, [x, y] px (a centreline node "
                                               "of the phantom); null: no phantom was given")
    episode_id: int | None = None
    outcome: str | None = None


class PackedObservation(BaseModel):
    """Bit-packed masks: ``np.packbits(mask.reshape(-1))`` of each H x W bool mask, base64."""

    height: int = Field(140, ge=1, le=2048)
    width: int = Field(140, ge=1, le=2048)
    vessel_packed: str = Field(description="base64 of np.packbits(vessel_mask.reshape(-1))")
    wire_packed: str = Field(description="base64 of np.packbits(wire_mask.reshape(-1))")
    torque: float = Field(ge=0, description="measured motor torque (same units as the threshold)")
    tip_x: float | None = None
    tip_y: float | None = None


class ActPublic(BaseModel):
    session_id: str
    t: int
    action: int = Field(examples=[0])
    action_name: str = Field(examples=["forward"])
    probs: list[float]
    model_id: int | None
    model_version: str | None = Field(examples=["casog-job3:v1"])
    selection: Selection = Field("greedy", description="how the deployment picked ``action`` "
                                                    "from ``probs``: their argmax, or a draw")
    safety: bool = Field(description="true: the torque was over the threshold and the answer is a retract")
    safety_reason: str | None = None
    server_ms: float
    inference_ms: float | None


class PolicySessionClose(BaseModel):
    outcome: Literal["success", "torque", "exit", "truncated", "stopped", "aborted"] = "stopped"
    """``stopped``: the operator ended it; ``aborted``: interrupted (an error, Ctrl-C, a lost connection)."""
