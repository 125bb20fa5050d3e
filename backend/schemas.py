"""Request (``...Create``) and response (``...Public``) bodies; ORM rows never leave the service as is."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any, Generic, Literal, TypeVar

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StringConstraints,
    ValidationInfo,
    field_validator,
)

from casog.sim.actions import N_ACTIONS
from casog.train.config import ALGOS, PRESETS

# The library's vocabulary, never a copy of it: ``Literal[("a", "b")]`` is ``Literal["a", "b"]``, so the
# OpenAPI schema still lists the allowed values as an enum.
Algorithm = Literal[ALGOS]
Preset = Literal[tuple(PRESETS)]
JobStatus = Literal["queued", "running", "succeeded", "failed", "canceled"]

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


# ----------------------------------------------------------------------------- operators, phantoms
class OperatorCreate(BaseModel):
    anon_id: str = Field(min_length=1, max_length=100, pattern=NO_CONTROL_CHARS, examples=["volunteer-1"])
    display_name: str | None = Field(None, max_length=200, pattern=NO_CONTROL_CHARS, examples=["V1"])
    experience: Note | None = Field(None, examples=["gamepad experience, no PCI experience"])


class OperatorPublic(Public):
    id: int
    anon_id: str
    display_name: str | None
    experience: str | None


class PhantomPublic(Public):
    id: str
    height: int
    width: int
    outset_x: float
    outset_y: float
    target_x: float
    target_y: float
    created_at: dt.datetime


MAX_PHANTOM_SIDE = 1024
"""The largest phantom image side (pixels); the simulator's is 140."""
MAX_PHANTOM_NODES = 20_000
"""Centerline nodes (about 1 px apart) of one phantom; the shipped one has 413."""
MAX_VESSEL_RADIUS = 32.0
Coordinate = Annotated[float, Field(ge=-4 * MAX_PHANTOM_SIDE, le=4 * MAX_PHANTOM_SIDE, allow_inf_nan=False)]
Side = Annotated[int, NotBool, Field(ge=1, le=MAX_PHANTOM_SIDE)]
NodeIndex = Annotated[int, NotBool, Field(ge=0, lt=MAX_PHANTOM_NODES)]


class PhantomDefinition(BaseModel):
    """The library's ``Phantom.to_json()``, bounded before anything is rasterised: at most
    ``MAX_PHANTOM_SIDE`` pixels a side, ``MAX_PHANTOM_NODES`` nodes, radii up to ``MAX_VESSEL_RADIUS``."""

    id: Key = Field(examples=["default"])
    name: str = Field("", max_length=200, pattern=NO_CONTROL_CHARS)
    shape: tuple[Side, Side] = Field(examples=[[140, 140]], description="(height, width) of the mask")
    nodes: list[tuple[Coordinate, Coordinate]] = Field(min_length=1, max_length=MAX_PHANTOM_NODES,
                                                       description="centerline points (x, y), pixels")
    edges: list[tuple[NodeIndex, NodeIndex]] = Field(max_length=MAX_PHANTOM_NODES)
    radius: list[Annotated[float, Field(gt=0, le=MAX_VESSEL_RADIUS, allow_inf_nan=False)]] = Field(
        min_length=1, max_length=MAX_PHANTOM_NODES, description="vessel radius at each node (pixels)")
    outset_node: NodeIndex
    target_node: NodeIndex


class PhantomCreate(BaseModel):
    """A phantom; the vessel mask is rasterised from the graph if not given."""

    definition: PhantomDefinition
    vessel_mask_png_base64: str | None = Field(None, description="base64 of a grayscale PNG of the definition's "
                                               "shape (pixels over 127 are vessel)")


# ----------------------------------------------------------------------------- sessions and episodes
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
    author: str = Field(description="the name of the API token that made it")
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
    spans: list[SpanPublic] = Field([], description="the reviewers' labelled time ranges, by t_start")
    start_episode_id: int | None = Field(None, description="a demonstration begun at a stored state (Demonstrate "
                                         "here): the episode it started from (null: the simulator's usual start)")
    start_t: int | None = Field(None, description="... and the step of that episode it started at")

    @field_validator("flags", mode="before")
    @classmethod
    def _flag_names(cls, v: list) -> list[str]:
        return [getattr(f, "flag", f) for f in v]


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
    kind: FilterText | None = Field("demonstration", description="demonstration, autonomous, or null for both")


SortKey = Literal["id", "length", "episode_reward", "backward_steps", "flags", "td_error", "disagreement"]


class EpisodeSort(BaseModel):
    """The order of the episode list: by ``key`` (``flags``: how many; ``td_error``: mean |TD error| under
    the model ``td_model_id``; ``disagreement``: 1 − that model's agreement with the recorded actions;
    episodes without a value last), ``asc`` or ``desc``, then by id."""

    key: SortKey = "id"
    order: Literal["asc", "desc"] = "asc"
    td_model_id: RowId | None = None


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


class OperatorStatsTable(BaseModel):
    operators: list[OperatorStats]
    overall: OperatorStats | None


# ----------------------------------------------------------------------------- datasets
MAX_DATASET_EPISODES = 100_000


class DatasetCreate(BaseModel):
    name: Name = Field(examples=["volunteers-v1"], description="1 to 200 characters, no control characters "
                       "(it names the export's file)")
    description: Note | None = None
    filter: EpisodeFilter = Field(default_factory=EpisodeFilter)
    episode_ids: list[RowId] | None = Field(None, max_length=MAX_DATASET_EPISODES,
                                            description="explicit episodes (instead of the filter)")


class DatasetPublic(Public):
    id: int
    name: str
    description: str | None
    filter: dict[str, Any]
    frozen_at: dt.datetime | None
    created_at: dt.datetime
    n_episodes: int
    episode_ids: list[int]


# ----------------------------------------------------------------------------- jobs, models
class JobCreate(BaseModel):
    algorithm: Algorithm = "casog"
    dataset_id: RowId
    preset: Preset = "smoke"
    overrides: dict[str, Any] = Field(default_factory=dict, examples=[{"batch_size": 32}])
    seed: Count = 0
    model_config = ConfigDict(json_schema_extra={"examples": [
        {"algorithm": "casog", "dataset_id": 1, "preset": "smoke", "overrides": {}, "seed": 0}]})


class AlgorithmPublic(BaseModel):
    name: str = Field(examples=["casog-no-per"])
    family: str = Field(examples=["casog"], description="the algorithm class that runs it: casog, bc, bcq or cql")
    description: str = Field(description="one line: the family's, and for an ablation the switches it changes")


class PresetPublic(BaseModel):
    name: str = Field(examples=["smoke"])
    pretrain_steps: int = Field(description="imitation pretraining steps (CASOG's; BC, BCQ and the no-pretrain "
                                            "ablation run the total in one loop)")
    rl_steps: int = Field(description="offline RL steps")
    batch_size: int
    overrides: dict[str, Any] = Field(description="the preset's changes to the paper's defaults "
                                                  "(``net.*``: the network's)")


class AlgorithmCatalog(BaseModel):
    """What ``POST /jobs`` accepts as ``algorithm`` and ``preset``, from the library (``casog.train``)."""

    algorithms: list[AlgorithmPublic]
    presets: list[PresetPublic]
    default_algorithm: str = Field(description="what a job gets without ``algorithm``")
    default_preset: str = Field(description="what a job gets without ``preset``")


class JobPublic(Public):
    id: int
    algorithm: str
    dataset_id: int
    preset: str
    overrides: dict[str, Any]
    seed: int
    config: dict[str, Any] | None = Field(
        None, description="the run spec: algorithm, preset, overrides and seed resolved into the library's "
                          "TrainConfig, what the trainer runs (null: a job queued before it was stored)")
    status: JobStatus
    stage: str | None
    progress: float
    current_step: int
    total_steps: int | None
    metrics: list[Any]
    heartbeat_at: dt.datetime | None
    worker: str | None
    attempts: int
    cancel_requested: bool
    error: str | None
    created_at: dt.datetime
    started_at: dt.datetime | None
    finished_at: dt.datetime | None
    model_id: int | None = None


class EvaluationPublic(Public):
    id: int
    model_id: int
    n_episodes: int
    seeds: list[Any]
    success_rate: float
    backward_steps_mean: float | None
    backward_steps_std: float | None
    episode_reward_mean: float
    episode_reward_std: float
    training_hours: float | None
    torque_stop_rate: float | None = Field(None, description="share of deliveries ended by a torque stop")
    created_at: dt.datetime


class GateOverridePublic(BaseModel):
    """A deployment that overrode the gate: who (the token's name and id) and why."""

    deployment_id: int
    by: str
    token_id: int | None
    reason: str
    at: dt.datetime


class GatePublic(BaseModel):
    """The deployment gate's verdict on a model's latest evaluation (docs/api.md, "Deployment gate").

    ``status``: ``pass``; ``fail`` (``reasons`` name each threshold missed, with the numbers);
    ``not_evaluated``; ``overridden`` (it fails, and was deployed anyway: ``override`` says by whom, why)."""

    status: Literal["pass", "fail", "not_evaluated", "overridden"]
    reasons: list[str]
    evaluation_id: int | None
    n_episodes: int | None
    success_rate: float | None
    torque_stop_rate: float | None
    min_success: float
    max_torque_stop_rate: float
    min_episodes: int
    override: GateOverridePublic | None = None


class ModelPublic(Public):
    id: int
    name: str
    version: int
    algorithm: str
    job_id: int | None
    dataset_id: int | None
    checkpoint_blob: str
    config: dict[str, Any]
    metrics: dict[str, Any]
    training_hours: float | None
    created_at: dt.datetime
    evaluations: list[EvaluationPublic]
    deployed: bool = False
    gate: GatePublic | None = None


class DeploymentCreate(BaseModel):
    model_id: RowId = Field(examples=[1])
    override_reason: str | None = Field(
        None, max_length=1000, pattern=r"^[^\x00]*$", examples=["bench test on the phantom, operator at the stop button"],
        description="deploy a model that does not pass the deployment gate: why (required then; recorded with "
                    "the token's name and shown on the models page)")


class DeploymentPublic(BaseModel):
    id: int
    model_id: int
    model_name: str
    model_version: int
    created_at: dt.datetime
    gate: str = Field("passed", description="passed, overridden, or unchecked (deployed before the gate existed)")
    override_by: str | None = None
    override_reason: str | None = None


# ----------------------------------------------------------------------------- policy endpoint
class PolicySessionCreate(BaseModel):
    phantom_id: Key | None = Field(None, examples=["default"])
    robot: str | None = Field(None, max_length=200, pattern=NO_CONTROL_CHARS, examples=["bench robot"])
    notes: Note | None = None


class PolicySessionPublic(BaseModel):
    id: str
    status: str
    n_steps: int
    model_id: int | None = Field(description="the model serving at the time of the answer")
    created_at: dt.datetime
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
    safety: bool = Field(description="true: the torque was over the threshold and the answer is a retract")
    safety_reason: str | None = None
    server_ms: float
    inference_ms: float | None


class PolicySessionClose(BaseModel):
    outcome: Literal["success", "torque", "exit", "truncated", "stopped", "aborted"] = "stopped"
    """``stopped``: the operator ended it; ``aborted``: interrupted (an error, Ctrl-C, a lost connection)."""


Scope = Literal["read", "upload", "train", "deploy", "robot", "admin"]


class TokenCreate(BaseModel):
    name: str = Field(min_length=1, max_length=100, pattern=NO_CONTROL_CHARS, examples=["bridge-lab-2"])
    scopes: list[Scope] = Field(["read"], min_length=1, examples=[["robot"], ["read", "upload"]],
                                description="read, upload, train, deploy, robot; admin = all and token management")


class TokenPublic(BaseModel):
    id: int
    name: str
    prefix: str
    scopes: list[str]
    created_at: dt.datetime
    token: str | None = Field(None, description="the secret, shown only in the answer that creates it")


class WhoAmI(BaseModel):
    name: str
    scopes: list[str]
    auth_required: bool


class ViewerLink(BaseModel):
    url: str = Field(description="open it in the browser: /viewer/?ticket=...&episode=N[&model=M]; the ticket "
                                 "is short-lived and signed, opening it sets the viewer cookie")
    expires_in_s: float


class Health(BaseModel):
    status: str
    checks: dict[str, Any] = {}


# ----------------------------------------------------------------------------- browser teleoperation
TELEOP_MAX_ACTIONS = 1000  # bounds one replay's cost; the simulator truncates at 200 steps anyway
InputDevice = Literal["keyboard", "gamepad", "buttons"]
ActionId = Annotated[int, Field(ge=0, lt=N_ACTIONS, strict=True, description="index into casog.sim.actions.ACTIONS")]


class TeleopInput(BaseModel):
    """One control sample of the page, mapped to an action by the server
    (``backend.services.teleop.action_for_input``): held keys, or the gamepad's sticks and R2."""

    device: Literal["keyboard", "gamepad"]
    keys: list[str] = Field([], max_length=16, examples=[["ArrowUp", "ArrowLeft", "Shift"]],
                            description="keyboard: the keys held (KeyboardEvent.key)")
    left_y: float = Field(0.0, ge=-1, le=1, description="gamepad axes[1], the left stick's Y (up is negative)")
    right_x: float = Field(0.0, ge=-1, le=1, description="gamepad axes[2], the right stick's X")
    r2: bool = Field(False, description="gamepad buttons[7] (R2) held: fast rotation")


class TeleopStep(BaseModel):
    """A delivery as the page keeps it, optionally with one more action (an id, or a control sample)."""

    phantom_id: str = Field(min_length=1, max_length=100, examples=["default"])
    seed: int = Field(ge=0, le=2**31 - 1, strict=True, examples=[7])
    actions: list[ActionId] = Field([], max_length=TELEOP_MAX_ACTIONS, examples=[[0, 0, 1]])
    action: ActionId | None = Field(None, description="append this action (the page's action buttons)")
    input: TeleopInput | None = Field(None, description="append the action this control sample maps to, if any")
    start: TeleopStart | None = Field(None, description="start at this stored state instead of the seed's start")


class TeleopState(BaseModel):
    phantom_id: str
    seed: int
    actions: list[int] = Field(description="the delivery so far: keep it and send it with the next request")
    appended: int | None = Field(description="the action this request added (null: none)")
    note: str | None = Field(None, description="why a control sample added no action")
    step: int
    max_steps: int
    last_action_name: str | None
    reward: float | None = Field(description="r of the last step")
    total_reward: float
    torque: float
    tip_x: float
    tip_y: float
    on_path: bool
    terminated: bool
    truncated: bool
    done: bool
    outcome: str | None = Field(description="success, torque, exit or truncated once done; null before")
    frame: str = Field(description="the camera frame, data:image/png;base64,...")
    start: TeleopStart | None = Field(None, description="the stored state the delivery started at (null: the seed's)")


class TeleopSave(BaseModel):
    phantom_id: str = Field(min_length=1, max_length=100, examples=["default"])
    seed: int = Field(ge=0, le=2**31 - 1, strict=True, examples=[7])
    actions: list[ActionId] = Field(min_length=1, max_length=TELEOP_MAX_ACTIONS, examples=[[0, 0, 1]])
    devices: list[InputDevice] | None = Field(None, max_length=TELEOP_MAX_ACTIONS,
                                              description="the input device of each action (same length)")
    notes: str | None = Field(None, max_length=2000)
    undos: int = Field(0, ge=0, description="how many steps the operator took back while delivering")
    operator_id: str | None = Field(None, min_length=1, max_length=100,
                                    description="only without a token (authentication off): who operated")
    start: TeleopStart | None = Field(None, description="the stored state the delivery started at (as in step)")


class TeleopSaved(BaseModel):
    session_id: int
    episode_id: int
    operator: str
    kind: str
    created: bool
    outcome: str
    length: int
    total_reward: float


class TeleopControls(BaseModel):
    control_period_s: float
    deadzone: float
    max_steps: int
    max_actions: int
    actions: list[dict[str, Any]]
    keys: dict[str, str]


# ---- model vs human (issue 11, item 1) -----------------------------------------------------------------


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


# ----------------------------------------------------------------------------- demonstrate here (issue 11, item 4)
class TeleopStart(BaseModel):
    """A stored state to start a teleoperated delivery at: step ``t`` of episode ``episode_id``, reached by
    replaying its first ``t`` actions from its seed (``backend.services.teleop.start_of``)."""

    episode_id: RowId
    t: Annotated[int, NotBool, Field(ge=0, le=MAX_ID, description="the step o_t, from 0")]


TeleopStep.model_rebuild()
TeleopState.model_rebuild()
TeleopSave.model_rebuild()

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
