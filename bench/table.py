"""The paper's table from whatever (method, seed) results a ``casog reproduce`` folder holds so far.

``casog reproduce`` writes its table only once every (method, seed) it was asked for has finished;
while a reproduction runs across sessions this prints the rows that exist, each over the seeds it has,
and says how many that is. Nothing is trained or evaluated.

    python bench/table.py --out runs/repro2 --data data/demos [--sample]
        [--extra "CASOG with A-LIX=runs/alix:casog"]

``--extra LABEL=FOLDER:ALGO`` appends a row from another ``casog reproduce`` folder (a variant trained
with ``--set`` overrides, whose result files carry the method's own name), after the ablations.
"""

from __future__ import annotations

from pathlib import Path

import typer

app = typer.Typer(add_completion=False)


def _row(label: str, out: Path, algo: str, seeds: list[int], sample: bool):
    """The row of ``algo``'s results in ``out`` over the seeds it has, and "n (seeds: success rates)";
    None if it has none."""
    from casog.evaluate import table_row
    from casog.reproduce import _load_result, _result_path

    found = [s for s in seeds if _result_path(out, algo, s, sample).exists()]
    if not found:
        return None, ""
    loaded = [_load_result(_result_path(out, algo, s, sample)) for s in found]
    rates = ", ".join(f"{100 * r.success_rate:.0f} %" for r, _ in loaded)
    return table_row(label, [r for r, _ in loaded], [h for _, h in loaded]), \
        f"{len(found)} ({', '.join(map(str, found))}: {rates})"


def _parse_extra(spec: str) -> tuple[str, Path, str]:
    label, sep, rest = spec.rpartition("=")
    folder, sep2, algo = rest.rpartition(":")
    if not (sep and sep2 and label and folder and algo):
        raise typer.BadParameter(f"{spec!r}: expected LABEL=FOLDER:ALGO")
    return label, Path(folder), algo


@app.command()
def main(out: Path = typer.Option(..., help="a casog reproduce output folder"),
         data: Path = typer.Option(..., help="the dataset folder (for the Human row)"),
         sample: bool = typer.Option(False, "--sample", help="the sampled-action results"),
         seeds: str = typer.Option("1,2,3", help="seeds to look for"),
         extra: list[str] = typer.Option([], "--extra", help="LABEL=FOLDER:ALGO: one more row, from another "
                                         "reproduce folder (repeatable)")) -> None:
    from casog.data import load_dataset
    from casog.evaluate import format_results, human_row
    from casog.reproduce import METHODS

    wanted = [int(x) for x in seeds.split(",")]
    sources = [(label, out, algo) for label, algo in METHODS] + [_parse_extra(e) for e in extra]
    rows, counts = [], []
    for label, folder, algo in sources:
        row, found = _row(label, folder, algo, wanted, sample)
        if row is not None:
            rows.append(row)
            counts.append(f"{label} {found}")
    n_main = sum(r.method in ("CASOG (ours)", "BC", "BCQ", "CQL") for r in rows)
    rows.insert(n_main, human_row(load_dataset(data).episodes))
    typer.echo("seeds per row: " + ", ".join(counts) + "\n")
    typer.echo(format_results(rows))


if __name__ == "__main__":
    app()
