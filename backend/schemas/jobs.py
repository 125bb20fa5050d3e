"""Training jobs: the request and the job as it runs."""

from __future__ import annotations

import datetime as dt
from typing import Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
)

from backend.schemas.algorithms import Algorithm, Preset
from backend.schemas.common import Count, Public, RowId

JobStatus = Literal["queued", "running", "succeeded", "failed", "canceled"]


class JobCreate(BaseModel):
    algorithm: Algorithm = "casog"
    dataset_id: RowId
    preset: Preset = "smoke"
    overrides: dict[str, Any] = Field(default_factory=dict, examples=[{"batch_size": 32}])
    seed: Count = 0
    model_config = ConfigDict(json_schema_extra={"examples": [
        {"algorithm": "casog", "dataset_id": 1, "preset": "smoke", "overrides": {}, "seed": 0}]})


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
