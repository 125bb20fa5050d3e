"""Datasets built from an episode filter or a list of ids."""

from __future__ import annotations

import datetime as dt
from typing import Any

from pydantic import (
    BaseModel,
    Field,
)

from backend.schemas.common import Name, Note, Public, RowId
from backend.schemas.episodes import EpisodeFilter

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
