"""``casog export`` and ``casog import``: a dataset folder to and from LeRobotDataset v3 and Minari."""

from __future__ import annotations

from pathlib import Path

import typer

FORMAT_HELP = "lerobot (LeRobotDataset v3.0: parquet + meta/) or minari (a Minari dataset, HDF5)."
EXTRA_HINT = "install the optional packages: pip install -c constraints.txt -e '.[interchange]'"


def _check_format(fmt: str) -> None:
    from casog.data.interchange import FORMATS

    if fmt not in FORMATS:
        raise typer.BadParameter(f"must be one of {', '.join(FORMATS)}", param_hint="--format")


def export_command(
    data: Path = typer.Argument(..., help="Dataset folder (phantoms/ and *.npz episodes), as "
                                "`casog dataset generate` writes it."),
    out: Path = typer.Argument(..., help="lerobot: the dataset folder to write (new or empty). minari: the "
                               "datasets root (what MINARI_DATASETS_PATH points at); the dataset goes in "
                               "OUT/<dataset-id>/."),
    fmt: str = typer.Option(..., "--format", help=FORMAT_HELP),
    dataset_id: str = typer.Option("casog/guidewire/demos-v0", "--dataset-id",
                                   help="minari: the dataset id (namespace/env/name-vN)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="lerobot: replace an earlier LeRobot export in OUT."),
) -> None:
    """Write a dataset folder as a LeRobot or Minari dataset (masks lossless; rewards[t] is a_t's)."""
    from casog.data.interchange import export_dataset

    _check_format(fmt)
    options = {"dataset_id": dataset_id} if fmt == "minari" else {"overwrite": overwrite}
    try:
        path = export_dataset(data, out, fmt, **options)
    except ImportError as e:
        raise typer.BadParameter(f"{e}; {EXTRA_HINT}", param_hint="--format") from e
    except (FileExistsError, FileNotFoundError, ValueError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(1) from e
    typer.echo(f"wrote {fmt} dataset {path}")
    if fmt == "minari":
        typer.echo(f"load it with MINARI_DATASETS_PATH={out} and minari.load_dataset({dataset_id!r})")


def import_command(
    src: Path = typer.Argument(..., help="lerobot: the dataset folder (meta/info.json). minari: the dataset's "
                               "folder, or a datasets root holding it (see --dataset-id)."),
    out: Path = typer.Argument(..., help="Dataset folder to write (phantoms/ and *.npz episodes)."),
    fmt: str = typer.Option(..., "--format", help=FORMAT_HELP),
    dataset_id: str | None = typer.Option(None, "--dataset-id",
                                          help="minari: which dataset under the root SRC (default: the only one)."),
) -> None:
    """Read a LeRobot or Minari dataset written by `casog export` back into our episode format."""
    from casog.data.interchange import import_dataset

    _check_format(fmt)
    options = {"dataset_id": dataset_id} if fmt == "minari" else {}
    try:
        ds = import_dataset(src, out, fmt, **options)
    except ImportError as e:
        raise typer.BadParameter(f"{e}; {EXTRA_HINT}", param_hint="--format") from e
    except (FileExistsError, FileNotFoundError, ValueError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(1) from e
    typer.echo(f"wrote {len(ds)} episodes ({ds.n_steps} steps) to {out}")


def register(app: typer.Typer) -> None:
    app.command("export")(export_command)
    app.command("import")(import_command)
