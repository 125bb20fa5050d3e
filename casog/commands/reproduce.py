"""``casog reproduce``: every method and ablation over the seeds, the paper's tables and figures."""

from __future__ import annotations

from pathlib import Path

import typer

from casog.commands import SELECTION_HELP, selection_of


def reproduce_command(
    preset: str = typer.Option(..., "--preset", help="Training preset: paper, paper70, cpu (its CASOG rows read "
                               "\"CASOG + BC term (cpu)\") or smoke."),
    data: Path = typer.Option(..., "--data", help="Dataset folder (e.g. from `casog dataset generate`)."),
    out: Path = typer.Option(..., "--out", help="Output folder: runs/, results/, table.md/.csv, figures."),
    seeds: str = typer.Option("0,1,2", "--seeds", help="Comma-separated training (and evaluation) seeds."),
    n: int = typer.Option(50, "--n", help="Deliveries per seed (paper: 50)."),
    methods: str = typer.Option("", "--methods", help="Comma-separated subset of algorithms (default: all)."),
    device: str = typer.Option("auto", "--device", help="auto (CUDA when present), cpu, cuda."),
    figures: bool = typer.Option(True, "--figures/--no-figures", help="Also train the 4:1 runs and draw PNGs."),
    selection: str = typer.Option("greedy", "--selection", help=SELECTION_HELP + " The runs are shared; the "
                                  "results and tables are kept apart (table-sampled.md, table-controls.md)."),
    sample: bool = typer.Option(False, "--sample", help="Evaluate by sampling from the policy: --selection sampled."),
    jobs: int = typer.Option(1, "--jobs", min=1, help="(method, seed) runs trained at once, one process each "
                             "(several runs on one GPU; on a CPU they share its cores)."),
    set_: list[str] = typer.Option([], "--set", help="key=value override of every run's config (repeatable); "
                                   "--set curve_every=5000 keeps each run's learning curve (learning_curves.png)."),
) -> None:
    """Train every method and ablation over the seeds, evaluate them with the paper's protocol and write
    the results table (Markdown, CSV) and TD-error figures. Resumable: finished (method, seed) results
    are skipped on a rerun, and a killed run continues from its last checkpoint."""
    from casog.evaluate import format_results, selection_suffix
    from casog.reproduce import reproduce
    from casog.train.config import parse_set

    selection = selection_of(selection, sample)
    algos = tuple(m.strip() for m in methods.split(",") if m.strip()) or None
    rows = reproduce(preset, data, out, tuple(int(s) for s in seeds.split(",") if s.strip()), n, algos, device,
                     figures, selection=selection, jobs=jobs, overrides=parse_set(set_) or None)
    typer.echo(format_results(rows))
    stem = "table" + selection_suffix(selection)
    typer.echo(f"wrote {out / (stem + '.md')}, {out / (stem + '.csv')}" + (" and figures" if figures else ""))


def register(app: typer.Typer) -> None:
    app.command("reproduce")(reproduce_command)
