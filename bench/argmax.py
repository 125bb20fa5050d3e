"""Whether a policy's greedy action is the mode of the gamepad's controls, or only of their product.
Prints, asserts nothing.

    .venv/bin/python bench/argmax.py RUN --data data/demos [--simulate 200 --seed 100]

The 10 actions are a product of controls (paper, "offline data collection"): the left stick's
translation b (forward, backward) and the right stick's rotation r (none, or CW/CCW at a slow or fast
speed): index = 5·b + r. The greedy action argmax π(b, r) is the joint mode. Where the volunteers
rotate most of the time but split the rotation over four actions, "no rotation" can be the joint mode
while most of the probability says rotate. On every dataset transition this prints, for the volunteers
and for the model's greedy action, how often a retraction (and a push) rotates; at the states where
the greedy action does not rotate, how much of π's mass on that translation rotates. Then the same
for the **per-control mode**: the translation by its marginal, then rotate or not by its conditional
marginal, then the direction, then the speed (``casog.train.policy.controls_mode``, the library's
``controls`` selection).

``--simulate N`` also runs N deliveries of evaluation seed ``--seed`` (not 1–3: a decoding rule is a
choice, and choices are made on disjoint seeds) with each rule and prints how they end (the loops are
the ``truncated`` ones; ``bench/loops.py`` prints their cycles).
"""

from __future__ import annotations

import collections
from pathlib import Path

import numpy as np
import torch
import typer

from casog.train.policy import N_ROTATIONS
from casog.train.policy import controls_mode as _controls_mode

app = typer.Typer(add_completion=False)


def controls_mode(p: np.ndarray) -> np.ndarray:
    """``casog.train.policy.controls_mode`` on numpy (N, 10) probabilities."""
    return _controls_mode(torch.from_numpy(np.ascontiguousarray(p))).numpy()


def _shares(actions: np.ndarray) -> str:
    back = actions >= N_ROTATIONS
    rot = actions % N_ROTATIONS != 0
    return (f"retractions {back.mean():6.1%}, of which rotate {rot[back].mean():6.1%}; "
            f"pushes rotate {rot[~back].mean():6.1%}")


@app.command()
def main(run: Path = typer.Argument(..., help="a trained model folder"),
         data: Path = typer.Option(..., help="dataset folder"),
         simulate: int = typer.Option(0, help="deliveries per rule in the simulator (0: none)"),
         seed: int = typer.Option(100, help="evaluation seed of --simulate (not 1, 2 or 3)")) -> None:
    from casog.data import load_dataset
    from casog.evaluate import simulate_deliveries
    from casog.train.policy import Policy
    from casog.train.td import td_and_policy
    from casog.train.trainer import load_transitions

    if simulate and seed in (1, 2, 3):
        raise typer.BadParameter("seeds 1, 2, 3 are the reported ones; compare rules on another", param_hint="--seed")
    policy = Policy.load(str(run), device="cpu")
    t = load_transitions(load_dataset(data))
    probs = td_and_policy(run, t, device="cpu").probs  # π(·|o_t) at every transition, as Policy serves it
    greedy, per_control = probs.argmax(-1), controls_mode(probs)
    print(f"{len(probs)} dataset transitions of {run}")
    for name, a in (("volunteers", np.asarray(t.action)), ("greedy (joint mode)", greedy),
                    ("per-control mode", per_control)):
        print(f"  {name:20s} {_shares(a)}")
    plain = greedy % N_ROTATIONS == 0
    q = probs.reshape(len(probs), 2, N_ROTATIONS)[np.arange(len(probs)), greedy // N_ROTATIONS]
    rot_mass = q[:, 1:].sum(-1) / q.sum(-1)
    print(f"greedy does not rotate at {plain.mean():.1%} of states; there π's mass on rotating, given that "
          f"translation: mean {rot_mass[plain].mean():.2f}, above one half at {(rot_mass[plain] > 0.5).mean():.1%}")
    print(f"the two rules differ at {(greedy != per_control).mean():.1%} of states")
    if not simulate:
        return

    def rule(pick):
        def act(o, po, pa):
            return pick(policy.probs(o, po, pa).float().numpy())
        return act

    for name, pick in (("greedy (joint mode)", lambda p: p.argmax(-1)), ("per-control mode", controls_mode)):
        ends = collections.Counter(d.outcome for d in simulate_deliveries(rule(pick), simulate, seed))
        print(f"{name:20s} seed {seed}, {simulate} deliveries: success {ends['success'] / simulate:.1%}  {dict(ends)}")


if __name__ == "__main__":
    app()
