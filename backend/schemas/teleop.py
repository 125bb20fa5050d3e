"""Browser teleoperation of the simulator."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    Field,
)

from backend.schemas.common import MAX_ID, NotBool, RowId
from backend.schemas.phantoms import Coordinate
from casog.sim.actions import N_ACTIONS

TELEOP_MAX_ACTIONS = 1000  # bounds one replay's cost; the simulator truncates at 200 steps anyway

TARGET_DESCRIPTION = ("where this delivery goes: an [x, y] point on the phantom, px (it snaps to the nearest "
                      "centreline node; GET /phantoms/{id}/targets lists the candidates); null: the phantom's own "
                      "target, or with a start the target of the start's episode")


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
    target: tuple[Coordinate, Coordinate] | None = Field(None, examples=[[33.5, 30.8]],
                                                         description=TARGET_DESCRIPTION)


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
    target: tuple[float, float] = Field(description="the target this delivery goes to, [x, y] px (its centreline node)")
    own_target: bool = Field(description="true: the phantom's own target")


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
    target: tuple[Coordinate, Coordinate] | None = Field(None, description=TARGET_DESCRIPTION + " (as in step); "
                                                         "stored as the episode's meta.target")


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


class TeleopStart(BaseModel):
    """A stored state to start a teleoperated delivery at: step ``t`` of episode ``episode_id``, reached by
    replaying its first ``t`` actions from its seed (``backend.services.teleop.start_of``)."""

    episode_id: RowId
    t: Annotated[int, NotBool, Field(ge=0, le=MAX_ID, description="the step o_t, from 0")]


TeleopStep.model_rebuild()


TeleopState.model_rebuild()


TeleopSave.model_rebuild()
