"""The paper's table from whatever (method, seed) results a ``casog reproduce`` folder holds so far.

``casog reproduce`` writes its table only once every (method, seed) it was asked for has finished;
while a reproduction runs across sessions this prints the rows that exist, each over the seeds it has,
and says how many that is. Nothing is trained or evaluated.

    python bench/table.py --out runs/repro2 --data data/demos [--selection sampled|controls]
        [--extra "CASOG with A-LIX=runs/alix:casog"]

``--extra LABEL=FOLDER:ALGO`` appends a row from another ``casog reproduce`` folder (a variant trained
with ``--set`` overrides, whose result files carry the method's own name), after the ablations.
``--outcomes PNG`` also draws how each row's deliveries ended (success, or the 200 steps run out, a
torque stop, the tip leaving the model), with each selection it has results of (greedy, sampled, the
per-control mode), over the seeds it has.
"""

from __future__ import annotations

from pathlib import Path

import typer

app = typer.Typer(add_completion=False)


def _found(out: Path, algo: str, seeds: list[int], selection: str) -> list[tuple[int, object, float]]:
    """(seed, SeedResult, training hours) of each of ``seeds`` whose result file ``out`` holds."""
    from casog.reproduce import _load_result, _result_path

    return [(s, *_load_result(_result_path(out, algo, s, selection))) for s in seeds
            if _result_path(out, algo, s, selection).exists()]


def _row(label: str, out: Path, algo: str, seeds: list[int], selection: str):
    """The row of ``algo``'s results in ``out`` over the seeds it has, and "n (seeds: success rates)";
    None if it has none."""
    from casog.evaluate import table_row

    found = _found(out, algo, seeds, selection)
    if not found:
        return None, ""
    rates = ", ".join(f"{100 * r.success_rate:.0f} %" for _, r, _ in found)
    return table_row(label, [r for _, r, _ in found], [h for _, _, h in found]), \
        f"{len(found)} ({', '.join(str(s) for s, _, _ in found)}: {rates})"


SELECTION_NAMES = {"greedy": "greedy", "sampled": "sampled", "controls": "per-control mode"}

OUTCOMES = {"success": ("success", "C2"), "truncated": ("200 steps run out (a loop)", "C1"),
            "torque": ("torque stop", "C3"), "exit": ("left the model", "C7")}


def outcome_shares(results) -> dict[str, float]:
    """The share of each outcome among the deliveries of ``results`` (SeedResults), in OUTCOMES' order."""
    ends = [d.outcome for r in results for d in r.deliveries]
    return {o: ends.count(o) / len(ends) for o in OUTCOMES} if ends else {}


def outcomes_figure(rows: list[tuple[str, dict[str, dict]]], path: Path) -> None:
    """Stacked bars, one per (row, selection) that has results: (label, {selection: shares}) → a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import PercentFormatter

    bars = [(label, mode, shares) for label, by_mode in rows for mode, shares in by_mode.items() if shares]
    gaps = len(rows)
    fig, ax = plt.subplots(figsize=(9, 0.31 * (len(bars) + gaps) + 1.2))
    ticks, names, y, last = [], [], 0.0, None
    for k, (label, mode, shares) in enumerate(bars):
        y -= 1.0 if last in (None, label) else 2.0  # a gap between rows
        last, left = label, 0.0
        for o, (name, colour) in OUTCOMES.items():
            w = shares.get(o, 0.0)
            ax.barh(y, w, left=left, color=colour, height=0.9, label=name if k == 0 else None)
            if w >= 0.06:
                ax.text(left + w / 2, y, f"{100 * w:.0f}", ha="center", va="center", fontsize=7)
            left += w
        ticks.append(y)
        names.append(f"{label}, {SELECTION_NAMES.get(mode, mode)}")
    ax.set_yticks(ticks, names, fontsize=7)
    ax.set_xlim(0, 1)
    ax.xaxis.set_major_formatter(PercentFormatter(1.0))
    ax.set_xlabel("share of the row's deliveries (50 per seed; bars labelled in %)")
    ax.legend(fontsize=7, ncol=4, loc="lower center", bbox_to_anchor=(0.5, 1.0), frameon=False)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _parse_extra(spec: str) -> tuple[str, Path, str]:
    label, sep, rest = spec.rpartition("=")
    folder, sep2, algo = rest.rpartition(":")
    if not (sep and sep2 and label and folder and algo):
        raise typer.BadParameter(f"{spec!r}: expected LABEL=FOLDER:ALGO")
    return label, Path(folder), algo


@app.command()
def main(out: Path = typer.Option(..., help="a casog reproduce output folder"),
         data: Path = typer.Option(..., help="the dataset folder (for the Human row)"),
         selection: str = typer.Option("greedy", "--selection", help="whose results: greedy, sampled or controls"),
         sample: bool = typer.Option(False, "--sample", help="the sampled-action results: --selection sampled"),
         seeds: str = typer.Option("1,2,3", help="seeds to look for"),
         preset: str = typer.Option("cpu", help="the preset OUT's runs trained at: it names CASOG's rows "
                                    "(cpu: \"CASOG + BC term (cpu)\"; casog.reproduce.method_label)"),
         extra: list[str] = typer.Option([], "--extra", help="LABEL=FOLDER:ALGO: one more row, from another "
                                         "reproduce folder (repeatable)"),
         outcomes: Path = typer.Option(None, help="also draw how each row's deliveries ended, with each "
                                       "selection it has results of, into this PNG")) -> None:
    from casog.commands import selection_of
    from casog.data import load_dataset
    from casog.evaluate import SELECTIONS, format_results, human_row
    from casog.reproduce import MAIN_ALGOS, METHODS, method_label

    selection = selection_of(selection, sample)
    wanted = [int(x) for x in seeds.split(",")]
    sources = [(method_label(algo, preset), out, algo) for _, algo in METHODS] + [_parse_extra(e) for e in extra]
    rows, counts, n_main = [], [], 0
    for i, (label, folder, algo) in enumerate(sources):
        row, found = _row(label, folder, algo, wanted, selection)
        if row is not None:
            rows.append(row)
            counts.append(f"{label} {found}")
            n_main += i < len(METHODS) and algo in MAIN_ALGOS
    rows.insert(n_main, human_row(load_dataset(data).episodes))
    typer.echo("seeds per row: " + ", ".join(counts) + "\n")
    typer.echo(format_results(rows))
    if outcomes is not None:
        shares = [(label, {m: outcome_shares([r for _, r, _ in _found(folder, algo, wanted, m)]) for m in SELECTIONS})
                  for label, folder, algo in sources]
        outcomes_figure([s for s in shares if any(s[1].values())], outcomes)
        typer.echo(f"wrote {outcomes}")


if __name__ == "__main__":
    app()
