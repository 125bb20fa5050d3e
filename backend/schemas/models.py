"""Model versions, their evaluations, the deployment gate and deployments."""

from __future__ import annotations

import datetime as dt
from typing import Any, Literal

from pydantic import (
    BaseModel,
    Field,
)

from backend.schemas.common import Key, Public, RowId
from casog.evaluate import SELECTIONS

Selection = Literal[SELECTIONS]
"""How the policy picks its action from π: one of ``casog.evaluate.SELECTIONS``."""


MAX_DEPLOYMENT_PHANTOMS = 100
"""The most phantoms one deployment may name."""


class PhantomFiguresPublic(BaseModel):
    """A model's figures on one phantom, from one evaluation."""

    phantom: str
    evaluation_id: int
    n_episodes: int
    success_rate: float
    torque_stop_rate: float | None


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
    selection: Selection = Field("greedy", description="greedy: each delivery took π's argmax (the paper's "
                                 "evaluation); sampled: it drew each action from π; controls: it took the "
                                 "per-control mode (each gamepad control by its own marginal)")
    phantom_set: Literal["default", "seen", "held-out"] = Field(
        "default", description="where the deliveries ran: the default phantom; the phantoms of the "
        "model's dataset (seen in training); the fixed held-out list no training set holds (unseen)")
    phantoms: list[str] = Field([], description="the phantoms' ids of an evaluation on many phantoms")
    per_phantom: list[PhantomFiguresPublic] = Field([], description="the figures on each phantom it ran on "
                                                    "(the default phantom's for one that names none)")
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
    selection: Selection = Field("greedy", description="the evaluations judged: those with this selection")
    phantoms: list[str] = Field(["default"], description="the phantoms judged: the deployment's (by default "
                                "those of the model's dataset; the default phantom for a model without one)")
    per_phantom: list[PhantomFiguresPublic] = Field([], description="each judged phantom's figures, from the "
                                                    "model's latest evaluation there (absent: never evaluated there)")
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
    gate: GatePublic | None = Field(None, description="the gate's verdict for a greedy deployment")
    gate_sampled: GatePublic | None = Field(None, description="the gate's verdict for a sampled deployment")
    gate_controls: GatePublic | None = Field(None, description="the gate's verdict for a per-control-mode "
                                             "deployment")


class DeploymentCreate(BaseModel):
    model_id: RowId = Field(examples=[1])
    selection: Selection = Field("greedy", description="how the policy endpoint picks each action from the "
                                 "model's π: its argmax (greedy, the paper's evaluation), a draw (sampled) or "
                                 "the per-control mode (controls); "
                                 "the gate judges the latest evaluation with the same selection")
    phantoms: list[Key] | None = Field(
        None, min_length=1, max_length=MAX_DEPLOYMENT_PHANTOMS, examples=[["default"]],
        description="the registered phantoms this deployment is for; the gate judges the model's success on "
                    "each of them. Default: the phantoms of the model's dataset (those it was trained on; the "
                    "default phantom for a model without a dataset)")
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
    selection: Selection = "greedy"
    phantoms: list[str] = Field([], description="the phantoms the deployment is for, as the gate judged them "
                                "([]: deployed before deployments named phantoms)")
    override_by: str | None = None
    override_reason: str | None = None
    deployed_by: str | None = Field(None, description="who deployed: the person's name, else the token's "
                                                      "(null: deployed before revision 0012)")
