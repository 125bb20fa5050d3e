"""``casog train``: CASOG, its ablations and the baselines, from a preset or one run spec (``--spec``)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import typer

from casog.train.names import ALGOS, CPU_PRESET, GPU_PRESET, PRESET_NAMES

if TYPE_CHECKING:
    from casog.train.config import TrainConfig


def train_command(
    algo: str | None = typer.Option(None, "--algo", help=f"One of: {', '.join(ALGOS)} (default casog)."),
    data: Path = typer.Option(..., "--data", help="Dataset folder (phantoms/ and *.npz episodes)."),
    preset: str | None = typer.Option(None, "--preset", help=f"Hyperparameter preset: {', '.join(PRESET_NAMES)} "
                                      f"(default {GPU_PRESET} on a CUDA device, {CPU_PRESET} without one)."),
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
    eval_every: int | None = typer.Option(None, "--eval-every", help="Learning curve: every K steps (and at the "
                                          "end of imitation and of the run) the current policy delivers "
                                          "--eval-n times in the simulator, greedy and by the per-control mode; "
                                          "'curve' lines of metrics.jsonl (config curve_every; 0: none, the "
                                          "default). Does not change the training."),
    eval_n: int | None = typer.Option(None, "--eval-n", help="Deliveries per learning-curve point and selection "
                                      "(default 50)."),
    eval_seed: int | None = typer.Option(None, "--eval-seed", help="Evaluation seed of the learning curve "
                                         "(default 1000: disjoint from the reported seeds 1-3 and the pilots' "
                                         "100-103)."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Train one model. Presets: paper (the paper's table: 40k imitation + 50k offline RL steps, 140x140,
    batch 128), paper70 (the paper's method and steps at 70x70, batch 64, A-LIX's shift halved), cpu
    ("CASOG + BC term (cpu)": 10k imitation + 2k offline RL steps with TD3+BC's behaviour term, a frozen
    encoder and no A-LIX; how long it takes: docs/algorithms.md, "How long a cpu run takes"), smoke
    (seconds). Without --preset or --spec: paper on a CUDA device, cpu without one (the device is
    --device's, auto by default)."""
    from casog.train import train

    curve = {k: v for k, v in (("curve_every", eval_every), ("curve_n", eval_n), ("curve_seed", eval_seed))
             if v is not None}
    cfg = resolve_config(algo, preset, spec, seed, device, set_, curve)
    result = train(cfg, data, out, resume=resume, progress=not quiet)
    last = next((m for m in reversed(result.metrics) if m["kind"] == "eval"), {})
    summary = ", ".join(f"{k}={v:.4g}" for k, v in last.items() if isinstance(v, float))
    typer.echo(f"{cfg.algo}: {result.step} steps → {out}" + (f" ({summary})" if summary else ""))


def resolve_config(algo: str | None, preset: str | None, spec: Path | None, seed: int | None,
                   device: str | None, set_: list[str], extra: dict | None = None) -> TrainConfig:
    """The run's config from ``--spec`` or from ``--algo``/``--preset``, then ``--seed``, ``--device``,
    ``extra`` (the learning curve's options) and the ``--set`` overrides (typed by the fields:
    ``--set rl_steps=1000``)."""
    from casog.train.config import TrainConfig, apply_overrides, make_config, parse_set

    given = {k: v for k, v in (("seed", seed), ("device", device)) if v is not None} | (extra or {})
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
    algo = algo or "casog"
    if preset is None:
        preset = default_preset(str(overrides.get("device", "auto")))
        typer.echo(f"preset {preset} ({'a CUDA device' if preset == GPU_PRESET else 'no CUDA device'}; "
                   "--preset chooses another)", err=True)
    if algo not in ALGOS:
        raise typer.BadParameter(f"must be one of {', '.join(ALGOS)}", param_hint="--algo")
    if preset not in PRESET_NAMES:
        raise typer.BadParameter(f"must be one of {', '.join(PRESET_NAMES)}", param_hint="--preset")
    try:
        return make_config(algo, preset, {"seed": 0, "device": "auto", **overrides})
    except ValueError as e:
        raise typer.BadParameter(str(e), param_hint="--set") from e


def default_preset(device: str) -> str:
    """The preset ``casog train`` takes without ``--preset``: the paper's 40k + 50k steps where ``device``
    (``auto``, ``cpu``, ``cuda:N``) is a CUDA device, the ``cpu`` preset's budget everywhere else."""
    from casog.train.runtime import resolve_device

    try:
        kind = resolve_device(device).type
    except RuntimeError:  # a device string torch does not know: the config's validation says so later
        kind = "cpu"
    return GPU_PRESET if kind == "cuda" else CPU_PRESET


def register(app: typer.Typer) -> None:
    app.command("train")(train_command)
