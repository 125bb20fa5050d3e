"""Operators (volunteers) and their statistics table."""

from __future__ import annotations

from pydantic import (
    BaseModel,
    Field,
)

from backend.schemas.common import NO_CONTROL_CHARS, Note, Public


class OperatorCreate(BaseModel):
    anon_id: str = Field(min_length=1, max_length=100, pattern=NO_CONTROL_CHARS, examples=["volunteer-1"])
    display_name: str | None = Field(None, max_length=200, pattern=NO_CONTROL_CHARS, examples=["V1"])
    experience: Note | None = Field(None, examples=["gamepad experience, no PCI experience"])


class OperatorPublic(Public):
    id: int
    anon_id: str
    display_name: str | None
    experience: str | None


class OperatorStats(BaseModel):
    """One column of the paper's volunteer table (Table 3); means of backward steps over successes."""

    operator: str
    episodes: int
    successes: int
    success_rate: float
    mean_backward_steps: float | None
    mean_episode_reward: float
    mean_high_speed_rotations: float
    mean_low_speed_rotations: float
    mean_steps: float | None = Field(None, description="mean episode length (steps), over all its episodes")


class OperatorPhantomStats(OperatorStats):
    """One operator's episodes on one phantom."""

    phantom: str


class OperatorStatsTable(BaseModel):
    operators: list[OperatorStats]
    overall: OperatorStats | None
    by_phantom: list[OperatorPhantomStats] = Field([], description="each operator on each phantom (operator, "
                                                   "then phantom order), the same episodes")
