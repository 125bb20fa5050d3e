"""The guidewire-delivery simulator: phantom, guidewire physics, gymnasium env, camera and preprocessing.

The env, the phantom and the physics are imported on first use of their names (PEP 562): ``import
casog.sim.actions`` — what a config or the API's schemas need — does not load the phantom's geometry and
scipy (0.3–0.5 s of every process that needs none of them: a worker's trainer call, the tests' fake
trainer, ``casog --help``). ``preprocess`` is imported at once: it is also a submodule's name, which an
import of the submodule would otherwise bind here in the function's place. The gymnasium id is registered
with its entry point as a string (no import of the env)."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from gymnasium.envs.registration import register, registry

from casog.sim.preprocess import iou, preprocess

ENV_ID = "casog/GuidewireDelivery-v0"

if ENV_ID not in registry:
    # no TimeLimit wrapper: the env truncates at SimParams.max_steps (200) itself
    register(id=ENV_ID, entry_point="casog.sim.env:GuidewireDeliveryEnv")

_LAZY = {
    "ACTIONS": "actions", "ACTION_NAMES": "actions", "N_ACTIONS": "actions", "START_ACTION": "actions",
    "Action": "actions", "GuidewireDeliveryEnv": "env", "Phantom": "phantom", "PhantomError": "phantom",
    "SimParams": "physics",
}

if TYPE_CHECKING:
    from casog.sim.actions import ACTION_NAMES, ACTIONS, N_ACTIONS, START_ACTION, Action
    from casog.sim.env import GuidewireDeliveryEnv
    from casog.sim.phantom import Phantom, PhantomError
    from casog.sim.physics import SimParams


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(f"casog.sim.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'casog.sim' has no attribute {name!r}")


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
