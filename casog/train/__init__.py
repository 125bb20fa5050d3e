"""Training: the one trainer, configs and presets, checkpoints, the policy object, TD errors."""

from casog.train.config import ALGOS, PRESETS, TrainConfig, make_config
from casog.train.policy import Policy, load_policy
from casog.train.td import td_errors
from casog.train.trainer import TrainResult, train

__all__ = ["ALGOS", "PRESETS", "Policy", "TrainConfig", "TrainResult", "load_policy", "make_config",
           "td_errors", "train"]
