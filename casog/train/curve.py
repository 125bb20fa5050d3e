"""Learning curves: the policy being trained, evaluated in the simulator while it trains (issue 30, A).

Every ``curve_every`` steps — and at the end of imitation pretraining (the run's own end-of-imitation
policy) and at the last step — the current online network is copied and delivers the guidewire
``curve_n`` times from the initial states of evaluation seed ``curve_seed`` on the dataset's first phantom
(to that phantom's own target: with ``observation="target"`` the network sees it), once per selection of
``curve_selections`` (greedy and the per-control mode by default; ``casog.evaluate.SELECTIONS``).
Each (step, selection) is one line of the run's ``metrics.jsonl`` with ``"kind": "curve"``, which the
readers of ``"train"`` and ``"eval"`` lines skip::

    {"step": 40000, "phase": "pretrain", "kind": "curve", "selection": "greedy", "success_rate": 0.74,
     "n": 50, "seed": 1000, "torque_stop_rate": 0.1, "reward_mean": 101.2, "backward_steps_mean": 17.0}

**Seeds.** The curve's default seed is 1000: disjoint from the reported table's evaluation seeds
(1, 2, 3), the pilots' (100, 101–103) and seed 0 (``docs/results/README.md``, "Seeds"). A seed's
deliveries start from ``SeedSequence(seed)``'s states (``casog.evaluate.simulate_deliveries``), so
another seed gives other initial states. A curve is for watching a run, never for choosing the
reported figures: those stay on seeds 1–3 with the final model.

**The training is not disturbed.** The evaluation runs on a copy of the network in eval mode (A-LIX
off), picks actions by argmax or the per-control mode (no draw), and runs inside
``torch.random.fork_rng`` with numpy's global state restored, so a run with a curve draws the same
batches and shifts, and computes the same losses, as one without (``tests/test_curves.py``). Sampled
selections draw from the policy's own generator, seeded by ``curve_seed``.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch

CURVE_KIND = "curve"
"""The ``kind`` of a learning-curve line in ``metrics.jsonl``."""


def curve_due(cfg: Any, step: int) -> bool:
    """Whether the curve has a point after ``step`` steps: every ``curve_every`` steps, at the end of
    imitation pretraining and at the end of the run (``curve_every`` 0: never)."""
    if cfg.curve_every <= 0 or step <= 0:
        return False
    return step % cfg.curve_every == 0 or step == cfg.pretrain_steps or step == cfg.total_steps


def curve_points(net: torch.nn.Module, cfg: Any, step: int, phase: str, phantom: Any = None,
                 device: torch.device | str = "cpu") -> list[dict]:
    """One metrics line per selection of ``cfg.curve_selections``: ``net`` (a copy of it) delivering
    ``cfg.curve_n`` times from seed ``cfg.curve_seed``'s initial states on ``phantom`` (None: the
    default phantom). Leaves every random state and ``net`` as they were."""
    from casog.evaluate import EvalReport, evaluate
    from casog.train.policy import Policy

    device = torch.device(device)
    devices = [device.index or 0] if device.type == "cuda" else []
    np_state = np.random.get_state()
    lines = []
    try:
        with torch.random.fork_rng(devices=devices):
            frozen = copy.deepcopy(net)
            for selection in cfg.curve_selections:
                policy = Policy(frozen, cfg, device=device, selection=selection, seed=cfg.curve_seed)
                # the network's own observation: with "target", the phantom's target as the third channel
                results = evaluate(_actions(policy), cfg.curve_n, (cfg.curve_seed,), phantom,
                                   observation=cfg.net.observation)
                report = EvalReport.of(results, selection=selection)
                lines.append({
                    "step": step, "phase": phase, "kind": CURVE_KIND, "selection": selection,
                    "success_rate": report.success_rate, "n": report.n_episodes, "seed": cfg.curve_seed,
                    "torque_stop_rate": report.torque_stop_rate, "reward_mean": report.episode_reward_mean,
                    "backward_steps_mean": report.backward_steps_mean,
                })
    finally:
        np.random.set_state(np_state)
    return lines


def _actions(policy: Any) -> Any:
    """The batch policy ``casog.evaluate.evaluate`` calls: (obs, prev_obs, prev_action) → actions."""
    return lambda o, po, pa: policy.act_batch(o, po, pa)[0]


def read_curve(rows: list[dict], selection: str | None = None) -> list[dict]:
    """The curve lines of a run's metrics records (optionally of one selection), in step order."""
    out = [r for r in rows if r.get("kind") == CURVE_KIND and (selection is None or r.get("selection") == selection)]
    return sorted(out, key=lambda r: r["step"])
