"""The paper's table from whatever (method, seed) results a ``casog reproduce`` folder holds so far.

``casog reproduce`` writes its table only once every (method, seed) it was asked for has finished;
while a reproduction runs across sessions this prints the rows that exist, each over the seeds it has,
and says how many that is. Nothing is trained or evaluated.

    python bench/table.py --out runs/repro2 --data data/demos [--sample]
"""

from __future__ import annotations

from pathlib import Path

import typer

app = typer.Typer(add_completion=False)


@app.command()
def main(out: Path = typer.Option(..., help="a casog reproduce output folder"),
         data: Path = typer.Option(..., help="the dataset folder (for the Human row)"),
         sample: bool = typer.Option(False, "--sample", help="the sampled-action results"),
         seeds: str = typer.Option("1,2,3", help="seeds to look for")) -> None:
    from casog.data import load_dataset
    from casog.evaluate import format_results, human_row, table_row
    from casog.reproduce import METHODS, _load_result, _result_path

    rows, counts = [], []
    for label, algo in METHODS:
        found = [s for s in (int(x) for x in seeds.split(",")) if _result_path(out, algo, s, sample).exists()]
        if found:
            loaded = [_load_result(_result_path(out, algo, s, sample)) for s in found]
            rows.append(table_row(label, [r for r, _ in loaded], [h for _, h in loaded]))
            counts.append(f"{label} {len(found)} ({','.join(map(str, found))})")
    n_main = sum(r.method in ("CASOG (ours)", "BC", "BCQ", "CQL") for r in rows)
    rows.insert(n_main, human_row(load_dataset(data).episodes))
    typer.echo("seeds per row: " + ", ".join(counts) + "\n")
    typer.echo(format_results(rows))


if __name__ == "__main__":
    app()
