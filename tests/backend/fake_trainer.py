#!/usr/bin/env python3
"""A stand-in for the ``casog`` CLI's ``train``/``eval``/``td`` commands, for queue tests that must be fast.

It follows the same contract as the real CLI the worker runs (see ``backend/worker.py``):

- ``train --spec FILE --data DIR --out OUT [--resume]`` reads the run spec as the real trainer does
  (``TrainConfig.load``) and runs its ``total_steps`` (a job's ``pretrain_steps``/``rl_steps`` overrides
  set them: :func:`tests.backend.fakes.spec_steps`). It writes ``OUT/metrics.jsonl`` (one JSON object per step
  with ``step`` and, like the real trainer's lines, no total: the worker takes it from the spec), a
  checkpoint it can ``--resume`` from, and at the end ``model.safetensors`` + ``config.json`` (the config
  it ran, with the model format marker, and ``fake.action`` for the fake policy).
- ``eval MODEL --n N --seeds S,... --device D --json FILE [--selection S] [--phantoms P]`` writes a fixed
  ``casog.evaluate.EvalReport`` (``--plan FILE``: each of its entries, as the real one reads them): 90 % success greedy, 96 % sampled, 93 % with the per-control mode; on
  the held-out phantoms (``--phantoms held-out``) 40 %, naming them ``generated-<seed>``. With
  ``--phantoms-from DIR`` (repeatable) it reads the phantoms and targets from the folder as the real one
  does (``casog.evaluate.phantoms_from``) and reports each one's deliveries at the selection's rate.

What no config field says comes from the environment, which the worker's trainer inherits:
``FAKE_TRAINER_SLEEP`` (seconds per step, default 0.05), ``FAKE_TRAINER_FAIL`` (non-empty: exit 3 at
step 2), ``FAKE_TRAINER_ACTION`` (the trained fake policy's action, default 0).
Every invocation is appended to ``OUT/invocations.jsonl`` so tests can check ``--resume``.
"""

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from casog.sim.phantom_sets import parse_phantom_seeds
from casog.train.config import MODEL_FORMAT_KEY, TrainConfig

SLEEP, FAIL, ACTION = "FAKE_TRAINER_SLEEP", "FAKE_TRAINER_FAIL", "FAKE_TRAINER_ACTION"


def train(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with (out / "invocations.jsonl").open("a") as f:
        f.write(json.dumps({"argv": sys.argv[1:], "pid": os.getpid(), "resume": args.resume}) + "\n")
    cfg = TrainConfig.load(args.spec)
    cfg.validate()
    steps, sleep = cfg.total_steps, float(os.environ.get(SLEEP, 0.05))
    start = 0
    ckpt = out / "checkpoint.json"
    if args.resume and ckpt.exists():
        start = json.loads(ckpt.read_text())["step"]
    metrics = out / "metrics.jsonl"
    if metrics.exists():  # like the real trainer: a resumed run rewrites the lines after its checkpoint
        keep = [ln for ln in metrics.read_text().splitlines() if ln.endswith("}") and json.loads(ln)["step"] <= start]
        metrics.write_text("".join(ln + "\n" for ln in keep))
    data = sorted(Path(args.data).glob("*.npz"))
    assert data and (Path(args.data) / "phantoms").is_dir(), "dataset folder without episodes/phantoms"
    for step in range(start + 1, steps + 1):
        time.sleep(sleep)
        if os.environ.get(FAIL) and step == 2:
            print("fake trainer: failing on purpose", file=sys.stderr)
            return 3
        with (out / "metrics.jsonl").open("a") as f:
            f.write(json.dumps({"step": step, "loss": 1.0 / step}) + "\n")
        tmp = out / ".checkpoint.tmp"
        tmp.write_text(json.dumps({"step": step}))
        os.replace(tmp, ckpt)  # atomic, as a real checkpoint must be
        print(f"step {step}/{steps}", flush=True)
    from safetensors.numpy import save_file

    save_file({"w": np.arange(4, dtype=np.float32)}, str(out / "model.safetensors"))
    (out / "config.json").write_text(json.dumps({MODEL_FORMAT_KEY: "casog-model-v1", **cfg.to_dict(),
                                                 "fake": {"action": int(os.environ.get(ACTION, 0))}}))
    return 0


SUCCESS = {"greedy": 0.9, "sampled": 0.96, "controls": 0.93}
"""The fixed success rate of each selection's evaluation."""
HELD_OUT_SUCCESS = 0.4
"""... and of the greedy one on the held-out phantoms (``--phantoms held-out``)."""


def evaluate_plan(args: argparse.Namespace) -> int:
    """``--plan FILE`` (as the real ``casog eval`` reads it): each entry's keys over the command line's."""
    for entry in json.loads(Path(args.plan).read_text()):
        seeds = entry.get("seeds", args.seeds)
        one = argparse.Namespace(**{**vars(args), **entry, "plan": None})
        one.seeds = seeds if isinstance(seeds, str) else ",".join(str(s) for s in seeds)
        one.phantoms_from = entry.get("phantoms_from", args.phantoms_from)
        evaluate(one)
    return 0


def evaluate(args: argparse.Namespace) -> int:
    if args.plan:
        return evaluate_plan(args)
    from casog.evaluate import (  # here: the other commands start without the simulator
        EvalReport,
        phantoms_from,
    )

    seeds = [int(s) for s in args.seeds.split(",")]
    if args.phantoms_from:
        return evaluate_on(args, seeds, phantoms_from(args.phantoms_from))
    phantoms = [] if args.phantoms is None else [f"generated-{s}" for s in parse_phantom_seeds(args.phantoms)]
    n = args.n * len(seeds) * max(1, len(phantoms))
    success = HELD_OUT_SUCCESS if args.phantoms == "held-out" else SUCCESS[args.selection]
    report = EvalReport(n_episodes=n, seeds=seeds, success_rate=success, success_rate_std=0.0,
                        backward_steps_mean=14.0, backward_steps_std=2.0, episode_reward_mean=120.0,
                        episode_reward_std=10.0, torque_stop_rate=0.0, outcomes={"success": n}, per_seed=[],
                        selection=args.selection, phantoms=phantoms)
    Path(args.json).write_text(report.to_json())
    return 0


def evaluate_on(args: argparse.Namespace, seeds: list[int], goals: list) -> int:
    """``--phantoms-from``: the phantoms (and targets) the library reads from the folders or files given
    (``casog.evaluate.phantoms_from``, as the real ``casog eval`` does), each (phantom, target, seed) with
    ``--n`` deliveries of which the selection's share succeed and the rest are truncated."""
    from casog.evaluate import EvalReport, SimDelivery, summarise_seed

    results = []
    for ph in goals:
        for seed in seeds:
            ok = round(SUCCESS[args.selection] * args.n)
            ds = [SimDelivery(seed, i < ok, "success" if i < ok else "truncated", 40, 3, 100.0 if i < ok else -20.0)
                  for i in range(args.n)]
            results.append(summarise_seed(seed, ds, ph.id))
    Path(args.json).write_text(EvalReport.of(results, selection=args.selection).to_json())
    return 0


def td(args: argparse.Namespace) -> int:
    """|δ_t| = 0.1·(t+1); π puts 0.91 on the model's ``fake.action`` (its ``config.json``'s, as the fake
    policy serves it; 0 for a model without one) and 0.01 on each other action: greedy = that action."""
    cfg = Path(args.model) / "config.json"
    action = int(json.loads(cfg.read_text()).get("fake", {}).get("action", 0)) if cfg.is_file() else 0
    pi = [0.91 if a == action else 0.01 for a in range(10)]
    out, policy = {}, {}
    for p in sorted(Path(args.data).glob("*.npz")):
        with np.load(p) as z:
            n = int(z["actions"].shape[0])
        out[p.name] = [0.1 * (t + 1) for t in range(n)]
        policy[p.name] = {"greedy": [action] * n, "probs": [pi] * n}
    Path(args.json).write_text(json.dumps({"episodes": out, "policy": policy}))
    return 0


def main() -> int:
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train")
    t.add_argument("--spec", required=True)
    t.add_argument("--data", required=True)
    t.add_argument("--out", required=True)
    t.add_argument("--resume", action="store_true")
    e = sub.add_parser("eval")
    e.add_argument("model")
    e.add_argument("--n", type=int, default=50)
    e.add_argument("--seeds", default="0,1,2")
    e.add_argument("--device", default="cpu")
    e.add_argument("--json")
    e.add_argument("--plan")
    e.add_argument("--selection", choices=sorted(SUCCESS), default="greedy")
    e.add_argument("--phantoms", default=None)
    e.add_argument("--phantoms-from", action="append", default=[])
    d = sub.add_parser("td")
    d.add_argument("--model", required=True)
    d.add_argument("--data", required=True)
    d.add_argument("--json", required=True)
    args = p.parse_args()
    if args.cmd == "train":
        return train(args)
    return evaluate(args) if args.cmd == "eval" else td(args)


if __name__ == "__main__":
    sys.exit(main())
