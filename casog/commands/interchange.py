"""``casog export`` and ``casog import``: a dataset folder to and from LeRobotDataset v3 and Minari."""

from __future__ import annotations

from pathlib import Path

import typer

FORMAT_HELP = "lerobot (LeRobotDataset v3.0: parquet + meta/) or minari (a Minari dataset, HDF5)."
EXTRA_HINT = "install the optional packages: pip install -c constraints.txt -e '.[interchange]'"


FORMAT_NAMES = {"lerobot": "a LeRobotDataset v3.0", "minari": "a Minari dataset"}


def _files(folder: Path) -> str:
    """``"12 files, 3.4 MB"``: what an export wrote under ``folder``."""
    sizes = [p.stat().st_size for p in folder.rglob("*") if p.is_file()]
    return f"{len(sizes)} file{'s' if len(sizes) != 1 else ''}, {sum(sizes) / 1e6:.1f} MB"


def _check_format(fmt: str) -> None:
    from casog.data.interchange import FORMATS

    if fmt not in FORMATS:
        raise typer.BadParameter(f"must be one of {', '.join(FORMATS)}", param_hint="--format")


def download_export(http, dataset_id: int, fmt: str, out: Path) -> Path:
    """A platform dataset in ``fmt`` (``GET /api/v1/datasets/{id}/export.zip?format=``) unpacked into ``out``
    (new or empty; for minari the datasets root, as a local export writes it). ``http``: an
    ``httpx.Client`` on the service, with its token. The zip goes to a temporary file beside ``out``
    first, so a broken download leaves nothing in ``out``; members that would leave it are refused."""
    import shutil
    import tempfile
    import zipfile
    from pathlib import PurePosixPath

    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out}: not empty; export into a new folder")
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out.parent, prefix=f".{out.name}.") as tmp:
        archive = Path(tmp) / "export.zip"
        with http.stream("GET", f"/api/v1/datasets/{dataset_id}/export.zip", params={"format": fmt}) as r:
            if r.status_code != 200:
                r.read()
                try:
                    message = r.json()["error"]["message"]
                except (ValueError, KeyError, TypeError):
                    message = r.text[:300]
                raise ValueError(f"the service answered {r.status_code}: {message}")
            with open(archive, "wb") as f:
                for chunk in r.iter_bytes():
                    f.write(chunk)
        staged = Path(tmp) / "out"
        with zipfile.ZipFile(archive) as zf:
            for name in zf.namelist():
                p = PurePosixPath(name)
                if p.is_absolute() or ".." in p.parts:
                    raise ValueError(f"the export holds {name!r}, a path outside its folder")
            zf.extractall(staged)
        if out.exists():
            out.rmdir()
        shutil.move(staged, out)
    return out


def export_command(
    data: str = typer.Argument(..., help="Dataset folder (phantoms/ and *.npz episodes), as "
                               "`casog dataset generate` writes it; with --url, a platform dataset's id."),
    out: Path = typer.Argument(..., help="lerobot: the dataset folder to write (new or empty). minari: the "
                               "datasets root (what MINARI_DATASETS_PATH points at); the dataset goes in "
                               "OUT/<dataset-id>/."),
    fmt: str = typer.Option(..., "--format", help=FORMAT_HELP),
    dataset_id: str = typer.Option("casog/guidewire/demos-v0", "--dataset-id",
                                   help="minari: the dataset id (namespace/env/name-vN)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="lerobot: replace an earlier LeRobot export in OUT."),
    url: str | None = typer.Option(None, "--url", help="Export a dataset of the platform at this URL "
                                   "(DATA is its id; the service writes the format, with annotations.json)."),
    token: str | None = typer.Option(None, "--token", envvar="CASOG_TOKEN", help="API token (with --url)."),
) -> None:
    """Write a dataset folder — or, with --url, a platform dataset — as a LeRobot or Minari dataset (masks
    lossless; rewards[t] is a_t's)."""
    from casog.data.interchange import export_dataset

    _check_format(fmt)
    if url is not None:
        import httpx

        if not data.isdigit():
            raise typer.BadParameter("with --url, DATA is the platform dataset's id (a number)", param_hint="DATA")
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        try:
            with httpx.Client(base_url=url.rstrip("/"), headers=headers, timeout=600) as http:
                path = download_export(http, int(data), fmt, out)
        except (httpx.HTTPError, FileExistsError, ValueError) as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(1) from e
        typer.echo(f"wrote platform dataset {data} as {FORMAT_NAMES[fmt]} to {path.resolve()} "
                   f"({_files(path)}, annotations.json among them)")
        return
    from casog.data.dataset import load_dataset

    options = {"dataset_id": dataset_id} if fmt == "minari" else {"overwrite": overwrite}
    try:
        dataset = load_dataset(Path(data))
        path = export_dataset(dataset, out, fmt, **options)
    except ImportError as e:
        raise typer.BadParameter(f"{e}; {EXTRA_HINT}", param_hint="--format") from e
    except (FileExistsError, FileNotFoundError, ValueError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(1) from e
    typer.echo(f"wrote {len(dataset)} episodes ({dataset.n_steps} steps) of {data} as {FORMAT_NAMES[fmt]} to "
               f"{path.resolve()} ({_files(path)})")
    if fmt == "minari":
        typer.echo(f"load it with MINARI_DATASETS_PATH={out.resolve()} and minari.load_dataset({dataset_id!r})")


def import_command(
    src: Path = typer.Argument(..., help="lerobot: the dataset folder (meta/info.json). minari: the dataset's "
                               "folder, or a datasets root holding it (see --dataset-id)."),
    out: Path = typer.Argument(..., help="Dataset folder to write (phantoms/ and *.npz episodes)."),
    fmt: str = typer.Option(..., "--format", help=FORMAT_HELP),
    dataset_id: str | None = typer.Option(None, "--dataset-id",
                                          help="minari: which dataset under the root SRC (default: the only one)."),
    mapping: Path | None = typer.Option(None, "--mapping", exists=True, dir_okay=False,
                                        help="JSON file naming the columns of a dataset casog did not write (wire "
                                        "mask or camera image, action and its table, reward, tip, phantom); see "
                                        "docs/interchange.md."),
) -> None:
    """Read a LeRobot or Minari dataset into our episode format: one `casog export` wrote, or, with
    --mapping, any whose observations are masks or camera frames and whose actions are discrete."""
    from casog.data.interchange import import_dataset

    _check_format(fmt)
    options = {"dataset_id": dataset_id} if fmt == "minari" else {}
    if mapping is not None:
        options["mapping"] = mapping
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
