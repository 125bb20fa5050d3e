"""What the offline-RL loop did to a pretrained policy: two model folders of one run (the end of
imitation pretraining and the end of training) compared on every dataset transition. Prints, asserts
nothing.

    .venv/bin/python bench/rl_drift.py BEFORE AFTER --data data/demos [--radius 6]

For each model: the imitation NLL −log π(a_t|o_t) over *all* transitions, uniformly (the training
metrics' NLL is over the sampled batch, which PER weights by |δ| in offline RL), the share of states
where the greedy action is the volunteer's, the entropy, and the share of "forward" among greedy
actions, over all states and at the states within ``--radius`` px of a bifurcation of the correct path.
Then the states whose greedy action the loop changed: how many, from which action to which, and, under
AFTER's critic (min over the ensemble of Q, eval mode), whether the new greedy action has the higher Q
and how often argmax_a Q(o, a) is the volunteer's action.
"""

from __future__ import annotations

import collections
from pathlib import Path

import numpy as np
import torch
import typer

app = typer.Typer(add_completion=False)


@torch.no_grad()
def _view(model: Path, t, dev: torch.device, batch: int = 256) -> dict[str, np.ndarray]:
    from casog.train.data import DeviceData
    from casog.train.td import load_algorithm

    algo = load_algorithm(model, dev)
    data = DeviceData(t, dev, algo.net.cfg)
    probs, qs = [], []
    for b in data.batches(batch):
        feat = algo.net.features(b.x, b.prev_action)
        probs.append(type(algo).action_probs(algo.net, feat, algo.cfg).float())
        if algo.has_q:
            qs.append(algo.net.q_values(feat).min(0).values.float())
    out = {"probs": torch.cat(probs).cpu().numpy()}
    if qs:
        out["q"] = torch.cat(qs).cpu().numpy()
    return out


@app.command()
def main(before: Path = typer.Argument(..., help="model folder at the end of pretraining"),
         after: Path = typer.Argument(..., help="model folder at the end of training"),
         data: Path = typer.Option(..., help="dataset folder"),
         radius: float = typer.Option(6.0, help="px from a bifurcation of the correct path")) -> None:
    from casog.data import load_dataset
    from casog.sim.actions import ACTION_NAMES
    from casog.train.trainer import load_transitions

    FORWARD = ACTION_NAMES.index("forward")  # noqa: N806
    ds = load_dataset(data)
    t = load_transitions(ds)
    phantom = next(iter(ds.phantoms.values()))
    near = phantom.near_bifurcation(t.tip, radius)
    dev = torch.device("cpu")
    views = {"before": _view(before, t, dev), "after": _view(after, t, dev)}
    a = t.action.astype(np.int64)
    n = len(a)
    print(f"{n} transitions, {int(near.sum())} within {radius:g} px of a bifurcation; "
          f"volunteers' forward share {np.mean(a == FORWARD):.3f} (all), {np.mean(a[near] == FORWARD):.3f} (bifurcations)")
    greedy = {}
    for name, v in views.items():
        p = v["probs"]
        g = p.argmax(-1)
        greedy[name] = g
        nll = -np.log(np.clip(p[np.arange(n), a], 1e-12, None))
        ent = -(p * np.log(np.clip(p, 1e-12, None))).sum(-1)
        print(f"{name:6s}: NLL {nll.mean():.3f} (bifurcations {nll[near].mean():.3f}), entropy {ent.mean():.3f}, "
              f"greedy = volunteer {np.mean(g == a):.3f} (bifurcations {np.mean(g[near] == a[near]):.3f}), "
              f"greedy forward {np.mean(g == FORWARD):.3f} (bifurcations {np.mean(g[near] == FORWARD):.3f})")
    changed = greedy["before"] != greedy["after"]
    print(f"greedy action changed at {int(changed.sum())} states ({changed.mean():.3f}; "
          f"bifurcations {int(changed[near].sum())}, {changed[near].mean():.3f}); of those the volunteer's action "
          f"was the old greedy one at {int((changed & (greedy['before'] == a)).sum())}, the new one at "
          f"{int((changed & (greedy['after'] == a)).sum())}")
    pairs = collections.Counter(zip(greedy["before"][changed], greedy["after"][changed], strict=True))
    for (x, y), c in pairs.most_common(8):
        print(f"  {ACTION_NAMES[x]:>20s} → {ACTION_NAMES[y]:<20s} {c}")
    q = views["after"].get("q")
    if q is not None:
        rows = np.flatnonzero(changed)
        higher = q[rows, greedy["after"][rows]] > q[rows, greedy["before"][rows]]
        qa = q.argmax(-1)
        print(f"AFTER's critic: the new greedy action has the higher Q at {higher.mean() if len(rows) else float('nan'):.3f} "
              f"of the changed states; argmax Q = volunteer's action at {np.mean(qa == a):.3f} of all states "
              f"({np.mean(qa[near] == a[near]):.3f} at bifurcations); argmax Q forward {np.mean(qa == FORWARD):.3f}; "
              f"Q spread max − min over actions {np.mean(q.max(-1) - q.min(-1)):.2f}, "
              f"Q(o, a) − max_a' Q {np.mean(q[np.arange(n), a] - q.max(-1)):.2f}")


if __name__ == "__main__":
    app()
