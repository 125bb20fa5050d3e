"""``casog eval MODEL``: the paper's evaluation protocol in the simulator."""

from __future__ import annotations

from pathlib import Path

import typer

from casog.commands import SELECTION_HELP, selection_of


def eval_command(
    model: Path = typer.Argument(..., help="A trained model folder (model.safetensors + config.json)."),
    n: int = typer.Option(50, "--n", help="Deliveries per seed (paper: 50)."),
    seeds: str = typer.Option("0,1,2", "--seeds", help="Comma-separated evaluation seeds (paper: 3)."),
    device: str = typer.Option("cpu", "--device", help="cpu, cuda, cuda:N, or auto (CUDA when present)."),
    json_out: Path | None = typer.Option(None, "--json", "--out", help="Also write the evaluation as JSON here "
                                         "(casog.evaluate.EvalReport: the summary and every seed's deliveries)."),
    selection: str = typer.Option("greedy", "--selection", help=SELECTION_HELP),
    sample: bool = typer.Option(False, "--sample", help="Sample actions from the policy: --selection sampled."),
    phantoms: str | None = typer.Option(
        None, "--phantoms", help="Evaluate on generated phantoms instead of the default one: 'held-out' (the "
        "fixed list every reported table uses), 'validation', or seeds and ranges like '3,7,10-12' "
        "(Phantom.generate(seed), each to its own target). N deliveries per phantom and seed."),
    phantoms_from: list[Path] | None = typer.Option(
        None, "--phantoms-from", help="Evaluate on the phantoms of a dataset folder (phantoms/ beside its "
        "*.npz episodes: each phantom to each target its episodes went to) or of a phantom file (<id>.json "
        "beside <id>.png, to its own target); repeat it for several. Any phantom, generated or not: what "
        "the service's worker evaluates a model on as 'seen'. N deliveries per phantom, target and seed."),
) -> None:
    """Run N deliveries per seed with the model's policy (greedy by default); print the results-table row."""
    from casog.evaluate import EvalReport, evaluate_model, format_results, generated_phantoms, table_row
    from casog.evaluate import phantoms_from as read_phantoms_from
    from casog.files import atomic_write_text
    from casog.sim.phantom_sets import parse_phantom_seeds

    if device == "auto":
        from casog.train.runtime import resolve_device

        device = str(resolve_device(device))
    selection = selection_of(selection, sample)
    seed_list = [int(s) for s in seeds.split(",") if s.strip()]
    if phantoms is not None and phantoms_from:
        raise typer.BadParameter("give --phantoms or --phantoms-from, not both", param_hint="--phantoms-from")
    try:
        phantom_list = None if phantoms is None else generated_phantoms(parse_phantom_seeds(phantoms))
    except ValueError as e:
        raise typer.BadParameter(str(e), param_hint="--phantoms") from None
    if phantoms_from:
        try:
            phantom_list = read_phantoms_from(phantoms_from)
        except (OSError, ValueError) as e:
            raise typer.BadParameter(str(e), param_hint="--phantoms-from") from None
    results = evaluate_model(str(model), n=n, seeds=seed_list, device=device, selection=selection,
                             phantoms=phantom_list)
    typer.echo(format_results([table_row(model.name, results)]))
    if json_out is not None:
        atomic_write_text(json_out, EvalReport.of(results, selection=selection).to_json())


def register(app: typer.Typer) -> None:
    app.command("eval")(eval_command)
