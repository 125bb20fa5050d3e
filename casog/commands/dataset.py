"""``casog dataset generate|stats``: the synthetic volunteer dataset."""

from __future__ import annotations

import json
from pathlib import Path

import typer

dataset_app = typer.Typer(
    help="Demonstration datasets: generate the synthetic volunteers' dataset, print statistics.",
    no_args_is_help=True,
    rich_markup_mode=None,  # plain help, as casog's own (casog/cli.py)
)


@dataset_app.command("generate")
def generate(
    out: Path = typer.Option(..., "--out", help="Folder to write the dataset into (created)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the volunteers' and the simulator's randomness "
                             "(and, with --phantoms, of the phantoms: seeds S*10000+i)."),
    phantoms: int | None = typer.Option(
        None, "--phantoms", min=1, max=10_000, help="Demonstrate on this many generated phantoms instead of the "
        "default one (never a held-out or validation phantom); dataset.json records their seeds."),
    targets_per_phantom: int = typer.Option(
        1, "--targets-per-phantom", min=1, help="With --phantoms: targets per phantom, its own first, then vessel "
        "ends two or more bifurcations from the inlet."),
    deliveries: int = typer.Option(6, "--deliveries", min=1, help="Deliveries per volunteer (and per phantom and "
                                   "target with --phantoms)."),
) -> None:
    """Write the default dataset (7 scripted volunteers x 6 deliveries on the default phantom), or, with
    --phantoms N, the volunteers on N generated phantoms and their targets."""
    from casog.demos.generate import generate_dataset, generate_phantoms_dataset

    if phantoms is None:
        if targets_per_phantom != 1:
            raise typer.BadParameter("needs --phantoms", param_hint="--targets-per-phantom")
        paths = generate_dataset(out, seed=seed, progress=True, deliveries=deliveries)
    else:
        try:
            paths = generate_phantoms_dataset(out, phantoms, seed=seed, targets_per_phantom=targets_per_phantom,
                                              deliveries=deliveries, progress=True)
        except ValueError as e:
            raise typer.BadParameter(str(e)) from None
    typer.echo(f"wrote {len(paths)} episodes to {out}")


@dataset_app.command("stats")
def stats(
    data: Path = typer.Argument(..., help="Dataset folder (phantoms/ and *.npz episodes)."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of the Markdown table."),
) -> None:
    """Per-volunteer table in the paper's layout: success, backward steps, reward, rotations."""
    from casog.data.dataset import load_dataset
    from casog.data.stats import format_table, table_json, volunteer_table

    rows = volunteer_table(load_dataset(data).episodes)
    typer.echo(json.dumps(table_json(rows), indent=2) if as_json else format_table(rows))


def register(app: typer.Typer) -> None:
    app.add_typer(dataset_app, name="dataset")
