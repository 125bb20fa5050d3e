"""``casog eval MODEL``: the paper's evaluation protocol in the simulator."""

from __future__ import annotations

from pathlib import Path

import typer


def eval_command(
    model: Path = typer.Argument(..., help="A trained model folder (model.safetensors + config.json)."),
    n: int = typer.Option(50, "--n", help="Deliveries per seed (paper: 50)."),
    seeds: str = typer.Option("0,1,2", "--seeds", help="Comma-separated evaluation seeds (paper: 3)."),
    device: str = typer.Option("cpu", "--device", help="cpu, cuda, cuda:N, or auto (CUDA when present)."),
    json_out: Path | None = typer.Option(None, "--json", "--out", help="Also write the evaluation as JSON here "
                                         "(casog.evaluate.EvalReport: the summary and every seed's deliveries)."),
    sample: bool = typer.Option(False, "--sample", help="Sample actions from the policy instead of the greedy argmax."),
) -> None:
    """Run N deliveries per seed with the model's policy (greedy by default); print the results-table row."""
    from casog.evaluate import EvalReport, evaluate_model, format_results, table_row
    from casog.files import atomic_write_text

    if device == "auto":
        from casog.train.runtime import resolve_device

        device = str(resolve_device(device))
    seed_list = [int(s) for s in seeds.split(",") if s.strip()]
    results = evaluate_model(str(model), n=n, seeds=seed_list, device=device, sample=sample)
    typer.echo(format_results([table_row(model.name, results)]))
    if json_out is not None:
        atomic_write_text(json_out, EvalReport.of(results).to_json())


def reproduce_command(
    preset: str = typer.Option(..., "--preset", help="Training preset: paper, cpu or smoke."),
    data: Path = typer.Option(..., "--data", help="Dataset folder (e.g. from `casog dataset generate`)."),
    out: Path = typer.Option(..., "--out", help="Output folder: runs/, results/, table.md/.csv, figures."),
    seeds: str = typer.Option("0,1,2", "--seeds", help="Comma-separated training (and evaluation) seeds."),
    n: int = typer.Option(50, "--n", help="Deliveries per seed (paper: 50)."),
    methods: str = typer.Option("", "--methods", help="Comma-separated subset of algorithms (default: all)."),
    device: str = typer.Option("auto", "--device", help="auto (CUDA when present), cpu, cuda."),
    figures: bool = typer.Option(True, "--figures/--no-figures", help="Also train the 4:1 runs and draw PNGs."),
    sample: bool = typer.Option(False, "--sample", help="Evaluate by sampling from the policy (table-sampled.md)."),
    jobs: int = typer.Option(1, "--jobs", min=1, help="(method, seed) runs trained at once, one process each "
                             "(several runs on one GPU; on a CPU they share its cores)."),
    set_: list[str] = typer.Option([], "--set", help="key=value override of every run's config (repeatable)."),
) -> None:
    """Train every method and ablation over the seeds, evaluate them with the paper's protocol and write
    the results table (Markdown, CSV) and TD-error figures. Resumable: finished (method, seed) results
    are skipped on a rerun."""
    from casog.evaluate import format_results
    from casog.reproduce import reproduce
    from casog.train.config import parse_set

    algos = tuple(m.strip() for m in methods.split(",") if m.strip()) or None
    rows = reproduce(preset, data, out, tuple(int(s) for s in seeds.split(",") if s.strip()), n, algos, device,
                     figures, sample=sample, jobs=jobs, overrides=parse_set(set_) or None)
    typer.echo(format_results(rows))
    stem = "table-sampled" if sample else "table"
    typer.echo(f"wrote {out / (stem + '.md')}, {out / (stem + '.csv')}" + (" and figures" if figures else ""))


def register(app: typer.Typer) -> None:
    app.command("eval")(eval_command)
    app.command("reproduce")(reproduce_command)
