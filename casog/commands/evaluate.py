"""``casog eval MODEL``: the paper's evaluation protocol in the simulator."""

from __future__ import annotations

from pathlib import Path

import typer


def eval_command(
    model: Path = typer.Argument(..., help="A trained model folder (model.safetensors + config.json)."),
    n: int = typer.Option(50, "--n", help="Deliveries per seed (paper: 50)."),
    seeds: str = typer.Option("0,1,2", "--seeds", help="Comma-separated evaluation seeds (paper: 3)."),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda."),
    out: Path | None = typer.Option(None, "--out", help="Also write the per-seed results as JSON here."),
) -> None:
    """Run N deliveries per seed with the model's greedy policy; print the results-table row."""
    from casog.evaluate import evaluate_model, format_results, seed_results_json, table_row

    seed_list = [int(s) for s in seeds.split(",") if s.strip()]
    results = evaluate_model(str(model), n=n, seeds=seed_list, device=device)
    typer.echo(format_results([table_row(model.name, results)]))
    if out is not None:
        out.write_text(seed_results_json(results))


def register(app: typer.Typer) -> None:
    app.command("eval")(eval_command)
