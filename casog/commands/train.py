"""``casog train`` (CASOG, ablations, baselines) and ``casog td`` (per-transition TD errors and π)."""

from __future__ import annotations

from pathlib import Path

import typer

from casog.train.config import ALGOS, PRESETS, TrainConfig


def train_command(
    algo: str | None = typer.Option(None, "--algo", help=f"One of: {', '.join(ALGOS)} (default casog)."),
    data: Path = typer.Option(..., "--data", help="Dataset folder (phantoms/ and *.npz episodes)."),
    preset: str | None = typer.Option(None, "--preset", help=f"Hyperparameter preset: {', '.join(PRESETS)} "
                                      "(default paper)."),
    spec: Path | None = typer.Option(None, "--spec", help="The whole config as JSON (a run spec, or a run's "
                                     "config.json) instead of --algo/--preset; --seed/--device/--set apply on top."),
    seed: int | None = typer.Option(None, "--seed", help="Seed of initialisation, sampling and A-LIX shifts "
                                    "(default 0)."),
    out: Path = typer.Option(..., "--out", help="Run folder: model.safetensors, config.json, metrics.jsonl."),
    set_: list[str] = typer.Option([], "--set", help="Override a config field, e.g. --set rl_steps=1000 "
                                   "--set net.downsample=2 --set valid_fraction=0.2 (repeatable)."),
    resume: bool = typer.Option(False, "--resume", help="Continue from OUT/checkpoint with its saved config."),
    device: str | None = typer.Option(None, "--device", help="auto (CUDA when present; the default), cpu, cuda, "
                                      "cuda:N."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Train one model. Presets: paper (40k imitation + 50k offline RL steps, the paper's table),
    cpu (about 10 minutes on 2 CPU cores), smoke (seconds)."""
    from casog.train import train

    cfg = resolve_config(algo, preset, spec, seed, device, set_)
    result = train(cfg, data, out, resume=resume, progress=not quiet)
    last = next((m for m in reversed(result.metrics) if m["kind"] == "eval"), {})
    summary = ", ".join(f"{k}={v:.4g}" for k, v in last.items() if isinstance(v, float))
    typer.echo(f"{cfg.algo}: {result.step} steps → {out}" + (f" ({summary})" if summary else ""))


def resolve_config(algo: str | None, preset: str | None, spec: Path | None, seed: int | None,
                   device: str | None, set_: list[str]) -> TrainConfig:
    """The run's config from ``--spec`` or from ``--algo``/``--preset``, then ``--seed``, ``--device``
    and the ``--set`` overrides (typed by the fields: ``--set rl_steps=1000``)."""
    from casog.train.config import apply_overrides, make_config, parse_set

    given = {k: v for k, v in (("seed", seed), ("device", device)) if v is not None}
    try:
        overrides = given | parse_set(set_)
    except ValueError as e:
        raise typer.BadParameter(str(e), param_hint="--set") from e
    if spec is not None:
        if algo is not None or preset is not None:
            raise typer.BadParameter("the spec holds the whole config; change a field with --set",
                                     param_hint="--algo/--preset")
        try:
            cfg = apply_overrides(TrainConfig.load(spec), overrides)
            cfg.validate()
        except (OSError, ValueError, TypeError) as e:
            raise typer.BadParameter(str(e), param_hint="--spec") from e
        return cfg
    algo, preset = algo or "casog", preset or "paper"
    if algo not in ALGOS:
        raise typer.BadParameter(f"must be one of {', '.join(ALGOS)}", param_hint="--algo")
    if preset not in PRESETS:
        raise typer.BadParameter(f"must be one of {', '.join(PRESETS)}", param_hint="--preset")
    try:
        return make_config(algo, preset, {"seed": 0, "device": "auto", **overrides})
    except ValueError as e:
        raise typer.BadParameter(str(e), param_hint="--set") from e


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

    from casog.train.td import episode_report, td_and_policy
    from casog.train.trainer import load_transitions

    if json_out is not None:
        report = episode_report(model, data, device=device)
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(report))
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
    app.command("train")(train_command)
    app.command("td")(td_command)
