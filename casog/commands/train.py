"""``casog train`` (CASOG, ablations, baselines) and ``casog td`` (per-transition TD errors)."""

from __future__ import annotations

from pathlib import Path

import typer

from casog.train.config import ALGOS, PRESETS


def train_command(
    algo: str = typer.Option("casog", "--algo", help=f"One of: {', '.join(ALGOS)}."),
    data: Path = typer.Option(..., "--data", help="Dataset folder (phantoms/ and *.npz episodes)."),
    preset: str = typer.Option("paper", "--preset", help=f"Hyperparameter preset: {', '.join(PRESETS)}."),
    seed: int = typer.Option(0, "--seed", help="Seed of initialisation, sampling and A-LIX shifts."),
    out: Path = typer.Option(..., "--out", help="Run folder: model.safetensors, config.json, metrics.jsonl."),
    set_: list[str] = typer.Option([], "--set", help="Override a config field, e.g. --set rl_steps=1000 "
                                   "--set net.downsample=2 --set valid_fraction=0.2 (repeatable)."),
    resume: bool = typer.Option(False, "--resume", help="Continue from OUT/checkpoint with its saved config."),
    device: str = typer.Option("auto", "--device", help="auto (CUDA when present), cpu, cuda, cuda:N."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Train one model. Presets: paper (40k imitation + 50k offline RL steps, the paper's table),
    cpu (about 10 minutes on 2 CPU cores), smoke (seconds)."""
    from casog.train import make_config, train
    from casog.train.config import parse_set

    if algo not in ALGOS:
        raise typer.BadParameter(f"must be one of {', '.join(ALGOS)}", param_hint="--algo")
    if preset not in PRESETS:
        raise typer.BadParameter(f"must be one of {', '.join(PRESETS)}", param_hint="--preset")
    try:
        cfg = make_config(algo, preset, {"seed": seed, "device": device, **parse_set(set_)})
    except ValueError as e:
        raise typer.BadParameter(str(e), param_hint="--set") from e
    result = train(cfg, data, out, resume=resume, progress=not quiet)
    last = next((m for m in reversed(result.metrics) if m["kind"] == "eval"), {})
    summary = ", ".join(f"{k}={v:.4g}" for k, v in last.items() if isinstance(v, float))
    typer.echo(f"{cfg.algo}: {result.step} steps → {out}" + (f" ({summary})" if summary else ""))


def td_command(
    model: Path = typer.Option(..., "--model", help="Run folder written by `casog train`."),
    data: Path = typer.Option(..., "--data", help="Dataset folder whose transitions to score."),
    out: Path | None = typer.Option(None, "--out", help="Write .npz or .csv (episode, step, tip, td); "
                                    "default: print the mean."),
    device: str = typer.Option("auto", "--device"),
) -> None:
    """Per-transition |TD error| of a trained model over a dataset (the review UI's heatmaps)."""
    import numpy as np

    from casog.train.td import td_errors
    from casog.train.trainer import load_transitions

    t = load_transitions(data)
    td = td_errors(model, t, device=device)
    if out is None:
        typer.echo(f"{len(td)} transitions, mean |TD| {td.mean():.4f}, max {td.max():.4f}")
        return
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix == ".csv":
        rows = np.column_stack([t.episode, t.step, t.tip[:, 0], t.tip[:, 1], td])
        np.savetxt(out, rows, delimiter=",", header="episode,step,tip_x,tip_y,td", comments="",
                   fmt=["%d", "%d", "%.2f", "%.2f", "%.6g"])
    elif out.suffix == ".npz":
        np.savez(out, td=td, episode=t.episode, step=t.step, tip=t.tip)
    else:
        raise typer.BadParameter("must end in .npz or .csv", param_hint="--out")
    typer.echo(f"wrote {len(td)} TD errors to {out}")


def register(app: typer.Typer) -> None:
    app.command("train")(train_command)
    app.command("td")(td_command)
