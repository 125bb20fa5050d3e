"""The library's algorithms and presets as the API serves them (never a copy of the vocabulary)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import (
    BaseModel,
    Field,
)

from casog.train.config import ALGOS, PRESETS

# The library's vocabulary, never a copy of it: ``Literal[("a", "b")]`` is ``Literal["a", "b"]``, so the
# OpenAPI schema still lists the allowed values as an enum.
Algorithm = Literal[ALGOS]


Preset = Literal[tuple(PRESETS)]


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
