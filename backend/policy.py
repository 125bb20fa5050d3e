"""The deployed policy, hot-swappable. A swap loads the new model, runs a test inference, then replaces
the reference in one assignment; a request holds the reference it started with, so requests in flight
never fail, and a model that fails to load or to infer never replaces the serving one.

Every API process has its own :class:`PolicyServer`; the ``deployments`` table is the truth, and a
process that finds a newer deployment there swaps to it before answering.
"""

from __future__ import annotations

import dataclasses
import importlib
import logging
import secrets
import sys
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from sqlalchemy.orm import Session

from backend.errors import InvalidInput, Unavailable
from backend.services import registry
from casog.sim.actions import N_ACTIONS, START_ACTION
from casog.sim.observation import check_observation, obs_channels
from casog.train.config import TrainConfig

if TYPE_CHECKING:
    from backend import models
    from backend.runtime import Runtime

log = logging.getLogger("casog.policy")

SYNC_EVERY_S = 1.0


def resolve(spec: str):
    """``module:function`` (``CASOG_POLICY_LOADER``) -> the function."""
    module, _, name = spec.partition(":")
    if not name:
        raise ValueError(f"policy loader {spec!r} is not 'module:function'")
    return getattr(importlib.import_module(module), name)


def input_shape(policy: Any, config: dict) -> tuple[int, int]:
    """(H, W) of the masks the policy takes: its own ``image_shape``, else its run's config (``config.json``,
    a ``TrainConfig``)."""
    shape = getattr(policy, "image_shape", None) or TrainConfig.from_dict(config).net.image_shape
    return int(shape[0]), int(shape[1])


def input_observation(policy: Any) -> str:
    """What the policy sees (``casog.sim.observation``): its own ``observation`` ("paper": vessel and wire
    masks; "target": and the target marked), "paper" for a loader's policy that does not say."""
    return check_observation(getattr(policy, "observation", None) or "paper")


def _limit_torch_threads(n: int) -> None:
    """``CASOG_POLICY_THREADS`` for the loaded policy, if it runs on torch (this process only infers)."""
    torch = sys.modules.get("torch")
    if n > 0 and torch is not None and torch.get_num_threads() != n:
        torch.set_num_threads(n)


@dataclass(frozen=True)
class Loaded:
    model_id: int
    label: str
    deployment_id: int | None
    policy: Any
    shape: tuple[int, int]
    selection: str = "greedy"
    """How ``policy`` picks its action from π (``casog.evaluate.SELECTIONS``; the deployment's)."""
    observation: str = "paper"
    """What ``policy`` sees (:func:`input_observation`): with "target", the recorder adds the session's target
    channel (``casog.sim.observation.target_mask``) to every observation it is given."""


def check_answer(action: Any, probs: Any) -> tuple[int, list[float]]:
    """Validate a policy's answer: an action in [0, 10) and 10 probabilities summing to 1."""
    a = int(action)
    p = np.asarray(probs, dtype=np.float64).reshape(-1)
    if not 0 <= a < N_ACTIONS:
        raise ValueError(f"action {a} outside [0, {N_ACTIONS})")
    if p.shape != (N_ACTIONS,) or not np.isfinite(p).all() or abs(p.sum() - 1.0) > 1e-3 or p.min() < -1e-6:
        raise ValueError(f"probabilities must be {N_ACTIONS} finite values summing to 1, got {p.tolist()}")
    return a, p.tolist()


class PolicyServer:
    def __init__(self, rt: Runtime):
        self.rt = rt
        self._current: Loaded | None = None
        self._swap_lock = threading.Lock()
        self._last_sync = 0.0
        self._failed: dict[int, str] = {}  # deployment id -> why loading it failed (not retried)

    @property
    def current(self) -> Loaded | None:
        return self._current

    def load(self, db: Session, model_id: int, deployment_id: int | None = None,
             selection: str = "greedy") -> Loaded:
        """Load and test a model without serving it; raises :class:`InvalidInput` if it is unusable.

        The loader (``CASOG_POLICY_LOADER``) is called as ``loader(folder)`` for a greedy deployment and
        as ``loader(folder, selection=S, seed=N)`` for another (``casog.evaluate.SELECTIONS``; N: fresh
        from the OS, so that processes and restarts of a sampled deployment draw independently)."""
        row = registry.get(db, model_id)
        folder = registry.materialise(self.rt.blobs, row, self.rt.models_dir)
        try:
            loader = resolve(self.rt.settings.policy_loader)
            policy = (loader(folder) if selection == "greedy"
                      else loader(folder, selection=selection, seed=secrets.randbits(63)))
            _limit_torch_threads(self.rt.settings.policy_threads)
            shape = input_shape(policy, row.config)
            observation = input_observation(policy)
            obs = np.zeros((obs_channels(observation), *shape), dtype=np.uint8)
            check_answer(*policy.act(obs, obs, START_ACTION))
        except Exception as e:
            raise InvalidInput(f"model {registry.label(row)} failed to load or to answer a test inference: "
                               f"{type(e).__name__}: {e}", field="model_id") from None
        return Loaded(row.id, registry.label(row), deployment_id, policy, shape, selection, observation)

    def deploy(self, db: Session, model_id: int, decision: registry.GateDecision) -> models.Deployment:
        """Load and test, record the deployment with how it passed the gate (``registry.decide``), then
        switch (the serving model is untouched on failure)."""
        with self._swap_lock:
            loaded = self.load(db, model_id, selection=decision.verdict.selection)
            dep = registry.record_deployment(db, model_id, decision)
            self._current = dataclasses.replace(loaded, deployment_id=dep.id)
            log.info("now serving %s, %s (deployment %s)", loaded.label, loaded.selection, dep.id)
            return dep

    def sync(self, db: Session, force: bool = False) -> Loaded | None:
        """Follow the latest deployment in the database (another process may have deployed)."""
        now = time.monotonic()
        if not force and now - self._last_sync < SYNC_EVERY_S:
            return self._current
        self._last_sync = now
        # What this process serves, read BEFORE the table: a swap by this process between the two reads
        # then shows as a changed reference under the lock below; read after, it would look like a newer
        # serving model than the deployment just read, and that (older) deployment would be loaded over it.
        cur = self._current
        dep = registry.current_deployment(db)
        if dep is None or (cur is not None and cur.deployment_id == dep.id) or dep.id in self._failed:
            return cur
        with self._swap_lock:
            if self._current is not cur:
                return self._current
            try:
                loaded = self.load(db, dep.model_id, dep.id, dep.selection)
            except InvalidInput as e:
                self._failed[dep.id] = e.message
                log.error("deployment %s not loaded, still serving %s: %s", dep.id, cur and cur.label, e.message)
                return cur
            self._current = loaded
            return loaded

    def require(self, db: Session) -> Loaded:
        loaded = self.sync(db)
        if loaded is None:
            raise Unavailable("no model is deployed: POST /api/v1/deployments {\"model_id\": ...} first")
        return loaded
