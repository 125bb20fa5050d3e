"""Record demonstrations of the scripted volunteers in the simulator: the default dataset."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

import casog
from casog.data.dataset import write_dataset
from casog.data.episode import Episode
from casog.demos.volunteers import VOLUNTEERS, Habits, VolunteerPolicy
from casog.sim.env import GuidewireDeliveryEnv
from casog.sim.phantom import Phantom

DELIVERIES_PER_VOLUNTEER = 6


def record_episode(
    env: GuidewireDeliveryEnv, act: Callable[[np.ndarray], int | None], seed: int, meta: dict,
    options: dict | None = None,
) -> Episode:
    """Run one delivery with ``act(obs) -> action`` and record it in the episode format.

    ``act`` may return ``None`` to stop before the env ends the delivery (an operator who stops, e.g.
    browser teleoperation replaying its actions); the outcome is then ``"stopped"``. ``options`` go to
    ``env.reset`` (``{"start_actions": [...]}``: the delivery starts where those actions lead).
    """
    obs, info = env.reset(seed=seed, options=options)
    wires, tips, torques, on_path = [obs[1].astype(bool)], [info["tip"]], [info["torque"]], [info["on_path"]]
    actions, rewards = [], []
    terminated = truncated = False
    while not (terminated or truncated):
        a = act(obs)
        if a is None:
            break
        obs, r, terminated, truncated, info = env.step(a)
        actions.append(a)
        rewards.append(r)
        wires.append(obs[1].astype(bool))
        tips.append(info["tip"])
        torques.append(info["torque"])
        on_path.append(info["on_path"])
    meta = {
        **meta,
        "seed": seed,
        "outcome": info["outcome"] or "stopped",
        "phantom_id": env.phantom.id,
        "software_version": casog.__version__,
    }
    return Episode(
        np.stack(wires),
        np.asarray(actions, dtype=np.int64),
        np.asarray(rewards, dtype=np.float32),
        np.asarray(tips, dtype=np.float32),
        np.asarray(torques, dtype=np.float32),
        np.asarray(on_path, dtype=bool),
        terminated,
        truncated,
        meta,
    )


def volunteer_episodes(
    seed: int = 0,
    phantom: Phantom | None = None,
    volunteers: tuple[Habits, ...] = VOLUNTEERS,
    deliveries: int = DELIVERIES_PER_VOLUNTEER,
    progress: bool = False,
) -> list[Episode]:
    """Each volunteer performs ``deliveries`` deliveries; seeds derive from ``seed``."""
    from tqdm import tqdm

    phantom = phantom or Phantom.default()
    env = GuidewireDeliveryEnv(phantom)
    ss = np.random.SeedSequence(seed)
    jobs = [(v, k) for v in volunteers for k in range(deliveries)]
    child = ss.spawn(len(jobs))
    out = []
    for (v, k), s in tqdm(list(zip(jobs, child, strict=True)), desc="demonstrations", disable=not progress):
        rng = np.random.default_rng(s)
        policy = VolunteerPolicy(v, phantom, env.params, rng)
        env_seed = int(rng.integers(2**31 - 1))
        meta = {"operator_id": v.name, "delivery": k + 1, "name": f"{v.name}_{k + 1:02d}"}
        out.append(record_episode(env, policy.act, env_seed, meta))
    return out


def generate_dataset(out: str | Path, seed: int = 0, progress: bool = False) -> list[Path]:
    """Write the default dataset (7 volunteers x 6 deliveries) to ``out``."""
    phantom = Phantom.default()
    episodes = volunteer_episodes(seed, phantom, progress=progress)
    return write_dataset(out, episodes, [phantom])
