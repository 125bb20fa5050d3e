"""The guidewire-delivery simulator: phantom, guidewire physics, gymnasium env, camera and preprocessing."""

from gymnasium.envs.registration import register, registry

from casog.sim.actions import ACTION_NAMES, ACTIONS, N_ACTIONS, START_ACTION, Action
from casog.sim.env import GuidewireDeliveryEnv
from casog.sim.phantom import Phantom, PhantomError
from casog.sim.physics import SimParams
from casog.sim.preprocess import iou, preprocess

ENV_ID = "casog/GuidewireDelivery-v0"

if ENV_ID not in registry:
    # no TimeLimit wrapper: the env truncates at SimParams.max_steps (200) itself
    register(id=ENV_ID, entry_point="casog.sim.env:GuidewireDeliveryEnv")

__all__ = [
    "ACTIONS",
    "ACTION_NAMES",
    "ENV_ID",
    "N_ACTIONS",
    "START_ACTION",
    "Action",
    "GuidewireDeliveryEnv",
    "Phantom",
    "PhantomError",
    "SimParams",
    "iou",
    "preprocess",
]
