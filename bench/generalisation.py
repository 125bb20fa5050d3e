"""The generalisation table of issue 29 (docs/results/generalisation.md): train on N generated phantoms,
evaluate on the ten held-out phantoms and on the training phantoms. Resumable: a finished step is
skipped, a killed training continues from its checkpoint (``casog train --resume``). Every step is the
documented CLI command, printed before it runs.

    nice -n 19 .venv/bin/python bench/generalisation.py --root ../gen --jobs 1   # from a worktree
    .venv/bin/python bench/generalisation.py --root ../gen --summary docs/results/generalisation

The plan (fixed before any number existed; docs/results/generalisation.md, "The rule"):
datasets N ∈ {1, 4, 16} phantoms (seed 1: phantom seeds 10000 … 10000 + N − 1, nested), 2 targets per
phantom × 3 deliveries per volunteer (42 episodes per phantom); CASOG + BC term (cpu) and BC at the
``cpu`` preset with ``net.observation=target``; training seeds 1, 2, 3; each model evaluated greedy and
with the per-control mode, 20 deliveries (seed 0) on each held-out phantom and each training phantom.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

NS = (1, 4, 16)
ALGOS = ("casog", "bc")
SEEDS = (1, 2, 3)
SELECTIONS = ("greedy", "controls")
DATA_SEED = 1
CASOG = [sys.executable, "-m", "casog.cli"]


def run(cmd: list[str]) -> None:
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def dataset(root: Path, n: int) -> Path:
    d = root / "data" / f"N{n}"
    if not (d / "dataset.json").exists():
        run([*CASOG, "dataset", "generate", "--out", str(d), "--phantoms", str(n), "--targets-per-phantom", "2",
             "--deliveries", "3", "--seed", str(DATA_SEED)])
    return d


def plan() -> list[tuple[int, str, int]]:
    """(seed, algo, N), in the order they run: every N of seed 1 first, CASOG before BC."""
    return [(s, a, n) for s in SEEDS for a in ALGOS for n in NS]


def train_and_eval(root: Path, seed: int, algo: str, n: int, threads: int) -> None:
    data = dataset(root, n)
    out = root / "runs" / f"{algo}-N{n}-s{seed}"
    if not (out / "done").exists():
        cmd = [*CASOG, "train", "--algo", algo, "--data", str(data), "--preset", "cpu", "--seed", str(seed),
               "--out", str(out), "--set", "net.observation=target", "--set", f"threads={threads}", "--quiet"]
        run(cmd + (["--resume"] if (out / "checkpoint").exists() else []))
        (out / "done").write_text("trained\n")
    train_seeds = ",".join(str(s) for s in json.loads((data / "dataset.json").read_text())["phantom_seeds"])
    for where, phantoms in (("heldout", "held-out"), ("train", train_seeds)):
        for sel in SELECTIONS:
            report = out / f"eval-{where}-{sel}.json"
            if not report.exists():
                run([*CASOG, "eval", str(out), "--phantoms", phantoms, "--n", "20", "--seeds", "0",
                     "--selection", sel, "--json", str(report)])


def summary(root: Path, dest: Path) -> None:
    """The table (markdown) and the figure of held-out success against N, from the finished runs."""
    import numpy as np

    rows, curves = [], {}
    for algo in ALGOS:
        for sel in SELECTIONS:
            for n in NS:
                held, train = [], []
                for s in SEEDS:
                    out = root / "runs" / f"{algo}-N{n}-s{s}"
                    for where, acc in (("heldout", held), ("train", train)):
                        f = out / f"eval-{where}-{sel}.json"
                        if f.exists():
                            acc.append(json.loads(f.read_text())["success_rate"])
                if held or train:
                    rows.append((algo, sel, n, held, train))
                    curves.setdefault((algo, sel), []).append((n, held))
    lines = ["| method | selection | N | runs | held-out success | training phantoms |", "|---|---|---|---|---|---|"]

    def cell(v):
        return f"{100 * np.mean(v):.1f} % ± {100 * np.std(v):.1f} ({', '.join(f'{100 * x:.0f}' for x in v)})" if v else "—"

    for algo, sel, n, held, train in rows:
        lines.append(f"| {algo} | {sel} | {n} | {len(held)} | {cell(held)} | {cell(train)} |")
    # why the held-out deliveries fail: how they end, and at which bifurcation kind (SimDelivery.failed_kind)
    lines += ["", "| method | selection | N | held-out deliveries | success | torque | exit | truncated | "
              "failed at a two-way | at the triple | past the last |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for algo, sel, n, _, _ in rows:
        ds = [d for s in SEEDS for f in [root / "runs" / f"{algo}-N{n}-s{s}" / f"eval-heldout-{sel}.json"]
              if f.exists() for r in json.loads(f.read_text())["per_seed"] for d in r["deliveries"]]
        if not ds:
            continue
        count = lambda key, v, ds=ds: sum(d.get(key) == v for d in ds)  # noqa: E731
        lines.append(f"| {algo} | {sel} | {n} | {len(ds)} | " + " | ".join(
            str(count("outcome", o)) for o in ("success", "torque", "exit", "truncated")) + " | " + " | ".join(
            str(count("failed_kind", k)) for k in ("two-way", "triple", "past the last")) + " |")
    dest.mkdir(parents=True, exist_ok=True)
    (dest / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for (algo, sel), pts in sorted(curves.items()):
        pts = [(n, h) for n, h in pts if h]
        if pts:
            ax.errorbar([p[0] for p in pts], [100 * np.mean(p[1]) for p in pts],
                        yerr=[100 * np.std(p[1]) for p in pts], marker="o", capsize=3, label=f"{algo}, {sel}")
    ax.axhline(95, ls=":", c="grey", label="zero-shot anchor (Scarponi et al. 2024, online RL)")
    ax.set_xscale("log", base=2)
    ax.set_xticks(NS, [str(n) for n in NS])
    ax.set_xlabel("training phantoms N")
    ax.set_ylabel("success on 10 held-out phantoms (%)")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(dest / "heldout_vs_n.png", dpi=120)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, required=True, help="where datasets and runs go (outside the checkout)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--only", default="", help="comma-separated algo-N-seed keys to run, e.g. casog-16-1")
    p.add_argument("--summary", type=Path, help="only summarise the finished runs into this folder")
    a = p.parse_args()
    if a.summary:
        summary(a.root, a.summary)
        return
    os.environ.setdefault("OMP_NUM_THREADS", str(a.threads))
    keys = set(filter(None, a.only.split(",")))
    for seed, algo, n in plan():
        if not keys or f"{algo}-{n}-{seed}" in keys:
            train_and_eval(a.root, seed, algo, n, a.threads)


if __name__ == "__main__":
    main()
