"""Demonstrate here: a phantom's regions and states ranked by TD error."""

from __future__ import annotations

from pydantic import (
    BaseModel,
    Field,
)

from backend.schemas.common import Public

HOTSPOT_MAX_STATES = 200


class HotspotState(BaseModel):
    """A step o_t of a stored episode ranked by its TD error under the model."""

    episode_id: int
    episode_name: str
    t: int
    td_error: float = Field(description="δ_TD at o_t as stored (the ranking is by |δ|)")
    tip_x: float
    tip_y: float
    region_id: int
    seed: int | None = Field(description="the episode's simulator seed, when the simulator can be put here")
    replayable: bool = Field(description="the simulator can be put at this state (Demonstrate here)")
    why_not: str | None = Field(description="why it cannot, when it cannot")
    n_demonstrations: int = Field(description="demonstrations already started at this state")


class HotspotRegion(BaseModel):
    """A piece of one branch of the phantom's centreline tree and the TD errors of the steps whose tip lies on it."""

    id: int
    branch: int
    on_path: bool
    depth_start: float = Field(description="arc length from the outset where it starts (px)")
    depth_end: float
    label: str
    points: list[tuple[float, float]] = Field(description="(x, y) of its centreline nodes in order (px)")
    n_steps: int
    mean_abs_td_error: float | None = Field(description="mean |δ| over its steps (null: no stored step lies on it)")
    max_abs_td_error: float | None
    worst: HotspotState | None = Field(description="its step of largest |δ|")
    n_demonstrations: int = Field(description="demonstrations begun at a stored state whose start lies on it")


class HotspotsPublic(BaseModel):
    model_id: int
    phantom_id: str
    region_px: float
    n_steps: int = Field(description="the model's stored TD errors on this phantom's episodes")
    regions: list[HotspotRegion] = Field(description="largest mean |δ| first; regions without steps last")
    states: list[HotspotState] = Field(description="largest |δ| first, at most per_episode from one episode")


class HotspotModel(Public):
    """A model version with TD errors stored on a phantom's episodes (the page's model choices)."""

    id: int
    name: str
    version: int
    algorithm: str
    n_steps: int
