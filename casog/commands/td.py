"""``casog td``: per-transition TD errors of a trained model over a dataset, with its policy's π."""

from __future__ import annotations

from pathlib import Path

import typer


def td_command(
    model: Path = typer.Option(..., "--model", help="Run folder written by `casog train`."),
    data: Path = typer.Option(..., "--data", help="Dataset folder whose transitions to score."),
    out: Path | None = typer.Option(None, "--out", help="Write .npz or .csv (episode, step, tip, td, greedy, "
                                    "p0..p9); default: print the means."),
    json_out: Path | None = typer.Option(None, "--json", help="Write the per-episode JSON the service stores: "
                                         "TD errors, greedy action and π per step, keyed by file name."),
    device: str = typer.Option("auto", "--device"),
) -> None:
    """Per-transition |TD error| of a trained model over a dataset (the review UI's heatmaps), with its
    policy's π over the 10 actions and greedy action at each step (model-vs-human review). A model
    without a Q-function (BC) gets π and greedy actions only."""
    import json

    import numpy as np

    from casog.files import atomic_write_text
    from casog.train.td import episode_report, td_and_policy
    from casog.train.trainer import load_transitions

    if json_out is not None:
        report = episode_report(model, data, device=device)
        json_out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(json_out, json.dumps(report))
        typer.echo(f"wrote π and greedy actions of {len(report['policy'])} episodes"
                   + (" with TD errors" if "episodes" in report else "") + f" to {json_out}")
        if out is None:
            return
    t = load_transitions(data)
    r = td_and_policy(model, t, device=device)
    agree = float((r.greedy == t.action).mean()) if len(t) else float("nan")
    if out is None:
        td = "" if r.td is None else f"mean |TD| {r.td.mean():.4f}, max {r.td.max():.4f}, "
        typer.echo(f"{len(t)} transitions, {td}greedy action = recorded action at {agree:.1%} of the steps")
        return
    out.parent.mkdir(parents=True, exist_ok=True)
    td = r.td if r.td is not None else np.full(len(t), np.nan, dtype=np.float32)
    if out.suffix == ".csv":
        rows = np.column_stack([t.episode, t.step, t.tip[:, 0], t.tip[:, 1], td, t.action, r.greedy, r.probs])
        np.savetxt(out, rows, delimiter=",", comments="",
                   header="episode,step,tip_x,tip_y,td,action,greedy," + ",".join(f"p{a}" for a in range(10)),
                   fmt=["%d", "%d", "%.2f", "%.2f", "%.6g", "%d", "%d"] + ["%.6f"] * 10)
    elif out.suffix == ".npz":
        np.savez(out, td=td, episode=t.episode, step=t.step, tip=t.tip, action=t.action, greedy=r.greedy,
                 probs=r.probs)
    else:
        raise typer.BadParameter("must end in .npz or .csv", param_hint="--out")
    typer.echo(f"wrote {len(t)} transitions (TD error, greedy action, π) to {out}")


def register(app: typer.Typer) -> None:
    app.command("td")(td_command)
