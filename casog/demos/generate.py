"""Record demonstrations of the scripted volunteers in the simulator: the default dataset, and datasets
that span generated phantoms and targets (:func:`generate_phantoms_dataset`)."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

import casog
from casog.data.dataset import write_dataset
from casog.data.episode import Episode
from casog.demos.volunteers import VOLUNTEERS, Habits, VolunteerPolicy
from casog.files import atomic_write_text
from casog.sim.env import GuidewireDeliveryEnv
from casog.sim.phantom import Phantom
from casog.sim.phantom_sets import training_phantom_seeds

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
    if env.phantom.target_node != env.base_phantom.target_node:  # another target than the phantom's own
        meta["target"] = list(env.target)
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
    target: int | None = None,
    prefix: str = "",
) -> list[Episode]:
    """Each volunteer performs ``deliveries`` deliveries; seeds derive from ``seed``. ``target`` (a node of
    ``phantom``) sends them to another target than the phantom's own (recorded as ``meta.target``);
    ``prefix`` starts each episode's name (datasets of many phantoms)."""
    from tqdm import tqdm

    phantom = phantom or Phantom.default()
    env = GuidewireDeliveryEnv(phantom)
    goal = phantom if target is None else phantom.with_target(target)
    options = None if target is None else {"target": int(target)}
    ss = np.random.SeedSequence(seed)
    jobs = [(v, k) for v in volunteers for k in range(deliveries)]
    child = ss.spawn(len(jobs))
    out = []
    for (v, k), s in tqdm(list(zip(jobs, child, strict=True)), desc="demonstrations", disable=not progress):
        rng = np.random.default_rng(s)
        policy = VolunteerPolicy(v, goal, env.params, rng)
        env_seed = int(rng.integers(2**31 - 1))
        meta = {"operator_id": v.name, "delivery": k + 1, "name": f"{prefix}{v.name}_{k + 1:02d}"}
        out.append(record_episode(env, policy.act, env_seed, meta, options))
    return out


def generate_dataset(out: str | Path, seed: int = 0, progress: bool = False,
                     deliveries: int = DELIVERIES_PER_VOLUNTEER) -> list[Path]:
    """Write the default dataset (7 volunteers x 6 deliveries) to ``out``."""
    phantom = Phantom.default()
    episodes = volunteer_episodes(seed, phantom, deliveries=deliveries, progress=progress)
    return write_dataset(out, episodes, [phantom])


DATASET_INFO = "dataset.json"
"""What a generated dataset of many phantoms was made from (seeds, targets), beside its episodes."""


def phantom_targets(phantom: Phantom, m: int, rng: np.random.Generator) -> list[int]:
    """``m`` target nodes of ``phantom``: its own, then ``m − 1`` others drawn from
    :meth:`Phantom.target_candidates` (vessel ends two or more bifurcations from the inlet). Raises
    ``ValueError`` when the phantom has fewer."""
    others = [t for t in phantom.target_candidates() if t != phantom.target_node]
    if m - 1 > len(others):
        raise ValueError(f"{phantom.id} has {len(others) + 1} targets, fewer than the {m} asked for")
    picked = rng.choice(len(others), size=m - 1, replace=False) if m > 1 else []
    return [phantom.target_node] + [others[int(i)] for i in sorted(picked)]


def generate_phantoms_dataset(out: str | Path, n_phantoms: int, seed: int = 0, targets_per_phantom: int = 1,
                              deliveries: int = DELIVERIES_PER_VOLUNTEER, progress: bool = False) -> list[Path]:
    """The seven volunteers on ``n_phantoms`` generated phantoms (seeds ``training_phantom_seeds(seed, n)``,
    never a held-out or validation one), ``targets_per_phantom`` targets each (the phantom's own first),
    ``deliveries`` deliveries per volunteer and target. Writes the episodes, the phantoms and
    ``dataset.json`` (the phantom seeds, the targets and the arguments)."""
    from tqdm import tqdm

    phantom_seeds = training_phantom_seeds(seed, n_phantoms)
    ss = np.random.SeedSequence([seed, n_phantoms, targets_per_phantom])
    episodes, phantoms, info = [], [], []
    for ps, child in tqdm(list(zip(phantom_seeds, ss.spawn(n_phantoms), strict=True)), desc="phantoms",
                          disable=not progress):
        ph = Phantom.generate(ps)
        rng = np.random.default_rng(child)
        targets = phantom_targets(ph, targets_per_phantom, rng)
        for j, node in enumerate(targets):
            eps = volunteer_episodes(int(rng.integers(2**31 - 1)), ph, deliveries=deliveries,
                                     target=None if node == ph.target_node else node, prefix=f"p{ps}_t{j}_")
            for e in eps:
                e.meta["phantom_seed"] = ps
            episodes += eps
        phantoms.append(ph)
        info.append({"seed": ps, "id": ph.id, "targets": [[round(float(v), 3) for v in ph.nodes[t]] for t in targets]})
    paths = write_dataset(out, episodes, phantoms)
    atomic_write_text(Path(out) / DATASET_INFO, json.dumps({
        "seed": seed, "n_phantoms": n_phantoms, "targets_per_phantom": targets_per_phantom,
        "deliveries_per_volunteer": deliveries, "phantom_seeds": phantom_seeds, "phantoms": info,
        "software_version": casog.__version__}, indent=1))
    return paths
