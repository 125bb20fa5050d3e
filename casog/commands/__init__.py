"""Command-line command groups; each module exposes ``register(app)``. Heavy imports stay inside the
command functions so that ``casog --help`` is instant."""

from __future__ import annotations

import typer

SELECTION_HELP = ("How the policy picks each action from π: greedy (its argmax, the paper's evaluation), "
                  "sampled (a draw) or controls (the per-control mode: each gamepad control by its own marginal).")


def selection_of(selection: str, sample: bool) -> str:
    """The ``--selection`` value, with ``--sample`` as the short form of ``--selection sampled``."""
    from casog.evaluate import SELECTIONS

    if selection not in SELECTIONS:
        raise typer.BadParameter(f"one of {', '.join(SELECTIONS)}, not {selection!r}", param_hint="--selection")
    if sample and selection not in ("greedy", "sampled"):
        raise typer.BadParameter(f"--sample means --selection sampled, not {selection}", param_hint="--sample")
    return "sampled" if sample else selection
