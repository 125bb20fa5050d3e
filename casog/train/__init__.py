"""Training: the one trainer, configs and presets, checkpoints, the policy object, TD errors.

Everything is imported on first use: the names of the algorithms and presets (``casog.train.names``)
without numpy, the config and presets without torch (the service validates job requests with them),
the trainer, the policy and the TD errors with torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from casog.train.config import ALGOS, PRESETS, TrainConfig, make_config
    from casog.train.policy import Policy, load_policy
    from casog.train.td import td_errors
    from casog.train.trainer import TrainResult, train

_LAZY = {"ALGOS": "casog.train.names", "PRESETS": "casog.train.config", "TrainConfig": "casog.train.config",
         "make_config": "casog.train.config", "Policy": "casog.train.policy", "load_policy": "casog.train.policy",
         "td_errors": "casog.train.td", "TrainResult": "casog.train.trainer", "train": "casog.train.trainer"}

__all__ = ["ALGOS", "PRESETS", "Policy", "TrainConfig", "TrainResult", "load_policy", "make_config",
           "td_errors", "train"]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'casog.train' has no attribute {name!r}")
