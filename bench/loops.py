"""Why a policy's deliveries run out the steps: the action cycle each one ends in. Prints, asserts nothing.

    .venv/bin/python bench/loops.py RUN [--seed 1] [--n 50] [--selection sampled] [--tail 40]

Replays the paper's evaluation of one model folder (the same ``n`` deliveries of evaluation seed
``--seed`` as ``casog eval`` / ``casog reproduce``), records every action, and for each delivery that
ends ``truncated`` (the 200-step limit) prints the smallest period with which its last ``--tail``
actions repeat exactly (none when they do not) and its last 8 actions; then how many of them cycle.
A deterministic policy that retracts and pushes again without rotating shows up as a short period.
"""

from __future__ import annotations

import collections
from pathlib import Path

import numpy as np
import typer

app = typer.Typer(add_completion=False)


def period(actions: list[int], longest: int = 20) -> int | None:
    """The smallest p ≤ ``longest`` with actions[k] == actions[k + p] for every k, or None."""
    return next((p for p in range(1, min(longest, len(actions) - 1) + 1)
                 if all(actions[k] == actions[k + p] for k in range(len(actions) - p))), None)


@app.command()
def main(run: Path = typer.Argument(..., help="a trained model folder"),
         seed: int = typer.Option(1, help="evaluation seed"), n: int = typer.Option(50, help="deliveries"),
         selection: str = typer.Option("greedy", help="greedy, sampled or controls (casog.evaluate.SELECTIONS)"),
         tail: int = typer.Option(40, help="how many last actions must repeat")) -> None:
    from casog.evaluate import simulate_deliveries
    from casog.sim.actions import ACTION_NAMES
    from casog.train.policy import Policy

    policy = Policy.load(str(run), device="cpu", selection=selection, seed=seed)
    calls: list[np.ndarray] = []

    def act(o, po, pa):
        a = np.asarray(policy.act_batch(o, po, pa)[0])
        calls.append(a.copy())
        return a

    deliveries = simulate_deliveries(act, n, seed)
    steps = np.array([d.steps for d in deliveries])
    actions: list[list[int]] = [[] for _ in deliveries]
    for t, a in enumerate(calls):  # call t acts for the deliveries still running, in index order
        for j, i in enumerate(np.flatnonzero(steps > t)):
            actions[i].append(int(a[j]))
    print(dict(collections.Counter(d.outcome for d in deliveries)))
    periods = collections.Counter()
    for i, d in enumerate(deliveries):
        if d.outcome == "truncated":
            p = period(actions[i][-tail:])
            periods[p] += 1
            print(f"delivery {i:3d}: period {p}, last actions:", " ".join(ACTION_NAMES[a] for a in actions[i][-8:]))
    cycling = sum(c for p, c in periods.items() if p is not None)
    print(f"truncated {sum(periods.values())}, of which {cycling} repeat exactly over their last {tail} actions;"
          f" periods {dict(sorted((p, c) for p, c in periods.items() if p is not None))}")


if __name__ == "__main__":
    app()
