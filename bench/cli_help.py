"""How long ``casog --help`` takes: N runs of a fresh interpreter, the median, least and most wall time,
and the CPU time of each run (user + system: what to compare on a machine that other work shares).
Prints figures; asserts nothing.

    .venv/bin/python bench/cli_help.py [--runs 10] [--tree DIR] [-- ARGS]   # default ARGS: --help

``--tree DIR`` runs the CLI of another checkout (``PYTHONPATH=DIR``; e.g. a ``git worktree`` of
``main`` for the figure before a change); the default is this one.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def run_once(tree: Path, args: list[str]) -> tuple[float, float]:
    """(wall seconds, CPU seconds) of one ``python -m casog.cli ARGS`` from ``tree``."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "casog.cli", *args], env=env, cwd=tree,
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode != 0:
        sys.exit(f"casog {' '.join(args)} failed ({done.returncode}): {done.stderr[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--tree", type=Path, default=REPO, help="the checkout whose CLI to run")
    parser.add_argument("args", nargs="*", default=["--help"], help="the CLI's arguments (after --)")
    a = parser.parse_args()
    tree = a.tree.resolve()
    run_once(tree, a.args)  # warm the file cache (and write .pyc files): not counted
    runs = [run_once(tree, a.args) for _ in range(a.runs)]
    wall, cpu = [r[0] for r in runs], [r[1] for r in runs]
    load = os.getloadavg()[0]
    print(f"casog {' '.join(a.args)} from {tree}, {a.runs} runs (load {load:.1f} on {os.cpu_count()} cores):")
    print(f"  wall: median {statistics.median(wall):.3f} s, min {min(wall):.3f}, max {max(wall):.3f}")
    print(f"  CPU:  median {statistics.median(cpu):.3f} s, min {min(cpu):.3f}, max {max(cpu):.3f}")


if __name__ == "__main__":
    main()
