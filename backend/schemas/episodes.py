"""Episodes: list items and details, per-step rows, filters and sorts, flags, spans, model vs human."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    Field,
    StringConstraints,
    ValidationInfo,
    field_validator,
)

from backend.schemas.common import NO_CONTROL_CHARS, Count, IsoDate, Note, Public, RowId

MAX_SPAN_LABEL = 50
"""A span's label is a short tag, as a flag is (``tip-lost``); the story goes in its note."""


SpanLabel = Annotated[str, StringConstraints(strip_whitespace=True, min_length=1, max_length=MAX_SPAN_LABEL,
                                             pattern=NO_CONTROL_CHARS)]


class SpanCreate(BaseModel):
    """A labelled time range of an episode: steps ``t_start..t_end``, both included, each with an action
    (``0 ≤ t_start ≤ t_end < length``; the episode's length is checked when it is stored)."""

    t_start: Count = Field(examples=[31])
    t_end: Count = Field(examples=[38])
    label: SpanLabel = Field(examples=["tip-lost"], description=f"1 to {MAX_SPAN_LABEL} characters (trimmed)")
    note: Note | None = Field(None, examples=["the tip left the image behind the catheter"])

    @field_validator("t_end")
    @classmethod
    def _end_after_start(cls, v: int, info: ValidationInfo) -> int:
        start = info.data.get("t_start")
        if start is not None and v < start:
            raise ValueError(f"t_end ({v}) is before t_start ({start})")
        return v


class SpanPublic(Public):
    id: int
    episode_id: int
    t_start: int
    t_end: int
    label: str
    note: str | None
    author: str = Field(description="who made it: the person's name, else the API token's")
    created_at: dt.datetime


class EpisodePublic(Public):
    id: int
    session_id: int
    index: int
    name: str
    blob_key: str
    operator_id: int
    phantom_id: str
    date: dt.date
    outcome: str
    success: bool
    length: int
    episode_reward: float
    backward_steps: int
    high_speed_rotations: int
    low_speed_rotations: int
    terminated: bool
    truncated: bool
    flags: list[str] = []
    notes: str | None
    notes_by: str | None = Field(None, description="who last wrote the notes (the person, else the token's name)")
    spans: list[SpanPublic] = Field([], description="the reviewers' labelled time ranges, by t_start")
    start_episode_id: int | None = Field(None, description="a demonstration begun at a stored state (Demonstrate "
                                         "here): the episode it started from (null: the simulator's usual start)")
    start_t: int | None = Field(None, description="... and the step of that episode it started at")

    @field_validator("flags", mode="before")
    @classmethod
    def _flag_names(cls, v: list) -> list[str]:
        return [getattr(f, "flag", f) for f in v]


class StepPublic(Public):
    t: int
    action: int | None
    action_name: str | None
    reward: float | None
    tip_x: float
    tip_y: float
    torque: float
    on_path: bool
    td_error: float | None = None


class EpisodeListItem(EpisodePublic):
    mean_abs_td_error: float | None = Field(None, description="mean |TD error| over the episode's steps under "
                                            "the model ``td_model_id`` (null: none given, or none stored)")
    agreement: float | None = Field(None, description="share of the steps where the greedy action of the model "
                                    "``td_model_id`` is the recorded one (null: none given, or none stored)")


class EpisodeDetail(EpisodePublic):
    steps: list[StepPublic]
    meta: dict[str, Any]
    td_computing: list[int] = Field([], description="an autonomous delivery: the models that served it whose "
                                    "TD errors are being computed (queued when the delivery closed)")
    td_failed: dict[int, str] = Field({}, description="... and those whose TD errors could not be computed: why")


class TDModelPublic(Public):
    """A model version that has per-step TD errors stored for an episode (``?td_model_id=`` choices)."""

    id: int
    name: str
    version: int
    algorithm: str
    n_steps: int = Field(description="how many of the episode's steps have a TD error of this model")


class EpisodeAnnotate(BaseModel):
    """Set flags (replacing them) and/or notes."""

    flags: list[Annotated[str, Field(min_length=1, max_length=50, pattern=NO_CONTROL_CHARS)]] | None = Field(
        None, max_length=50, examples=[["tracking-lost"]])
    notes: Note | None = Field(None, examples=["wire slipped in the driver at t=40"])


FilterText = Annotated[str, Field(min_length=1, max_length=200, pattern=NO_CONTROL_CHARS)]


class EpisodeFilter(BaseModel):
    operator: FilterText | None = Field(None, description="operator anon_id")
    phantom: FilterText | None = None
    outcome: FilterText | None = None
    success: bool | None = None
    date_from: IsoDate | None = None
    date_to: IsoDate | None = None
    flag: FilterText | None = None
    unflagged: bool | None = Field(None, description="true: only episodes without any flag")
    label: FilterText | None = Field(None, description="only episodes with a span of this label")
    flagged: bool | None = Field(None, description="true: only episodes with at least one flag")
    min_length: Count | None = None
    max_length: Count | None = None
    session_id: RowId | None = None
    robot: FilterText | None = Field(None, description="the session's robot (as uploaded, e.g. casog-sim)")
    kind: FilterText | None = Field("demonstration", description="demonstration, autonomous, or null for both")


SortKey = Literal["id", "length", "episode_reward", "backward_steps", "flags", "td_error", "disagreement"]


class EpisodeSort(BaseModel):
    """The order of the episode list: by ``key`` (``flags``: how many; ``td_error``: mean |TD error| under
    the model ``td_model_id``; ``disagreement``: 1 − that model's agreement with the recorded actions;
    episodes without a value last), ``asc`` or ``desc``, then by id."""

    key: SortKey = "id"
    order: Literal["asc", "desc"] = "asc"
    td_model_id: RowId | None = None


class PolicyModelPublic(Public):
    """A model version with π stored for an episode (``GET /episodes/{id}/policy?model_id=`` choices)."""

    id: int
    name: str
    version: int
    algorithm: str
    n_steps: int
    agreement: float = Field(description="share of the steps where its greedy action is the recorded one")
    n_disagree: int


class PolicyStepPublic(Public):
    t: int
    action: int | None = Field(description="the recorded a_t (the volunteer's, or what the endpoint sent)")
    greedy: int = Field(description="argmax π(·|o_t): the model's greedy action")
    greedy_name: str
    probs: list[float] = Field(description="π(a|o_t) for a = 0..9")
    agrees: bool


class EpisodePolicy(BaseModel):
    """A model's π and greedy action at each step of an episode beside the recorded actions (computed by
    the worker in the TD pass and stored)."""

    episode_id: int
    model: PolicyModelPublic
    action_names: list[str] = Field(description="the names of the actions 0..9 (the indices of ``probs``)")
    disagree_steps: list[int] = Field(description="the steps t where the greedy action is not the recorded one")
    steps: list[PolicyStepPublic]


class ServedStepPublic(Public):
    t: int
    model_id: int | None
    action: int = Field(description="what the endpoint answered (the retract on a safety event)")
    action_name: str
    probs: list[float] = Field(description="the served policy's distribution over the 10 actions")
    safety: bool = Field(description="the torque was over the threshold and the answer was a retract")
    torque: float


class EpisodeServed(BaseModel):
    """What the policy endpoint served at each step of an autonomous delivery (``policy_steps``); no
    policy session and no steps for a demonstration."""

    episode_id: int
    policy_session: str | None
    action_names: list[str] = Field(description="the names of the actions 0..9 (the indices of ``probs``)")
    safety_steps: list[int]
    steps: list[ServedStepPublic]
