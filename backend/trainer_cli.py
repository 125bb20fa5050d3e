"""The worker's default trainer executable: ``python -m backend.trainer_cli {train,eval,td} ...``.

A thin command line over the library's Python API (``casog.train.make_config``/``train``,
``casog.evaluate.evaluate_model``/``table_row``, ``casog.train.td.episode_report``) with the contract the worker
relies on (and ``tests/backend/fake_trainer.py`` imitates):

- ``train --algo A --data DIR --preset P --seed S --out OUT [--set key=JSON ...] [--resume]`` writes
  ``OUT/config.json``, ``OUT/metrics.jsonl`` (``step`` per line), ``OUT/checkpoint/``, ``OUT/model.safetensors``.
- ``eval MODEL --episodes N --seed S [--seed S2 ...] --json FILE``: one results-table row as JSON.
- ``td --model MODEL --data DIR --json FILE``: ``{"episodes": {"<file>.npz": [|δ_t|, ...]}, "policy":
  {"<file>.npz": {"greedy": [a_t, ...], "probs": [[π_t(0..9)], ...]}}}`` (``casog.train.td.episode_report``;
  no ``episodes`` for a model without Q).

It runs in its own process, so torch never loads into the API or the worker's watcher, and the worker can
stop it. Set ``CASOG_TRAINER_COMMAND`` to use another executable with the same contract.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path


def _train(a: argparse.Namespace) -> int:
    from casog.train import make_config, train

    overrides = {k: json.loads(v) for k, _, v in (s.partition("=") for s in a.set)}
    cfg = make_config(a.algo, a.preset, overrides, seed=a.seed)
    result = train(cfg, a.data, a.out, resume=a.resume, progress=True)
    print(f"trained {cfg.algo} to step {result.step} in {a.out}", flush=True)
    return 0


def _nan_to_none(v: float) -> float | None:
    return None if v is None or math.isnan(v) else v


def _eval(a: argparse.Namespace) -> int:
    from casog.evaluate import evaluate_model, table_row

    seeds = a.seed or [0]
    import torch

    device = "cuda" if torch.cuda.is_available() else "cpu"  # a GPU worker evaluates on its GPU
    results = evaluate_model(a.model, n=a.episodes, seeds=seeds, device=device)
    row = table_row(Path(a.model).name, results)
    ends = [d.outcome for r in results for d in r.deliveries]
    out = {"n_episodes": a.episodes * len(seeds), "seeds": seeds, "success_rate": row.success[0],
           "torque_stop_rate": ends.count("torque") / max(1, len(ends)),  # the deployment gate reads it
           "outcomes": {o: ends.count(o) for o in sorted(set(ends))},
           "success_rate_std": _nan_to_none(row.success[1]),
           "backward_steps_mean": _nan_to_none(row.backward_mean[0]),
           "backward_steps_std": _nan_to_none(row.backward_std[0]),
           "episode_reward_mean": row.reward_mean[0], "episode_reward_std": _nan_to_none(row.reward_std[0]) or 0.0,
           "per_seed": [{"seed": r.seed, "success_rate": r.success_rate, "backward_mean": _nan_to_none(r.backward_mean),
                         "reward_mean": r.reward_mean} for r in results]}
    Path(a.json).write_text(json.dumps(out))
    return 0


def _td(a: argparse.Namespace) -> int:
    from casog.train.td import episode_report

    Path(a.json).write_text(json.dumps(episode_report(a.model, a.data, device="auto")))
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m backend.trainer_cli")
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train")
    t.add_argument("--algo", required=True)
    t.add_argument("--data", required=True)
    t.add_argument("--preset", required=True)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--out", required=True)
    t.add_argument("--set", action="append", default=[], help="override key=JSON value, e.g. net.downsample=2")
    t.add_argument("--resume", action="store_true")
    e = sub.add_parser("eval")
    e.add_argument("model")
    e.add_argument("--episodes", type=int, default=50)
    e.add_argument("--seed", type=int, action="append")
    e.add_argument("--json", required=True)
    d = sub.add_parser("td")
    d.add_argument("--model", required=True)
    d.add_argument("--data", required=True)
    d.add_argument("--json", required=True)
    a = p.parse_args(argv)
    return {"train": _train, "eval": _eval, "td": _td}[a.cmd](a)


if __name__ == "__main__":
    sys.exit(main())
