"""Training curves of several runs side by side, from their ``metrics.jsonl`` files: one PNG, one panel
per metric, one line per run (runs sharing a label share a colour). Nothing is trained or evaluated.

    python bench/curves.py --out docs/results/alix_row.png \
        --run "CASOG=docs/results/critic-joint-7c53259/metrics/casog-s1.metrics.jsonl" \
        --run "CASOG with A-LIX=runs/alix/runs/casog-s1/metrics.jsonl" [--key imitation --key entropy]

A ``--run`` path is a ``metrics.jsonl`` file or a run folder holding one. A key is plotted against the
step from whichever records hold it: the training loop's (``"kind": "train"``, every ``log_every``
steps) or the evaluations' (``"kind": "eval"``: ``td_train``, ``td_valid``, ``shift``, every
``eval_every`` steps, drawn with markers). A vertical line marks the switch from imitation pretraining
to offline RL where a run has one. The paper's figure of TD error on the training and the held-out set:

    python bench/curves.py --out td_train_valid.png --key td_train --key td_valid --sharey \
        --run "CASOG=runs/tdvalid/noalix" --run "CASOG with A-LIX=runs/tdvalid/alix"

``--success`` draws the learning curve instead: success rate in the simulator against the training
step, one panel per selection (greedy, the per-control mode), from the runs' ``"kind": "curve"`` lines
(``casog train --eval-every K``; ``casog.reproduce.learning_curve_figure``, which ``casog reproduce``
draws too):

    python bench/curves.py --success --out docs/results/learning_curves.png \
        --run "CASOG as printed (70×70)=runs/paper70-s1000" --run "CASOG + BC term (cpu)=runs/cpu-s1000"
"""

from __future__ import annotations

import json
from pathlib import Path

import typer

app = typer.Typer(add_completion=False)

TITLES = {
    "imitation": "imitation NLL of the data action (J_im)",
    "entropy": "policy entropy H[π(o)] (nats)",
    "q_data": "E[Q(o, a)] on the batch",
    "alpha": "α",
    "nd": "A-LIX's ND of the last layer's gradient",
    "shift": "A-LIX's S (pixels)",
    "critic": "critic loss J(Q)",
    "td_train": "mean |TD error|, training episodes",
    "td_valid": "mean |TD error|, held-out episodes",
}


def read_metrics(path: Path) -> list[dict]:
    """The training and evaluation records of a ``metrics.jsonl`` file (or of the one in a run folder)."""
    if path.is_dir():
        path = path / "metrics.jsonl"
    if not path.is_file():
        raise typer.BadParameter(f"{path}: no metrics.jsonl there")
    rows = [json.loads(ln) for ln in path.read_text().splitlines() if ln.strip()]
    return [r for r in rows if r.get("kind") in ("train", "eval", "curve")]


def _parse_run(spec: str) -> tuple[str, Path]:
    label, sep, path = spec.rpartition("=")  # a label may hold "=" ("S₀ = 0.625 px"), a path seldom
    if not (sep and label and path):
        raise typer.BadParameter(f"{spec!r}: expected LABEL=PATH")
    return label, Path(path)


@app.command()
def main(out: Path = typer.Option(..., help="the PNG to write"),
         run: list[str] = typer.Option(..., "--run", help="LABEL=PATH (a metrics.jsonl or a run folder); repeatable"),
         key: list[str] = typer.Option(["imitation", "entropy", "q_data", "nd"], "--key",
                                       help="metrics to plot, one panel each; repeatable"),
         title: str = typer.Option("", help="a title over the panels"),
         sharey: bool = typer.Option(False, help="one y scale for every panel"),
         success: bool = typer.Option(False, "--success", help="the learning curve (success rate against "
                                      "step, one panel per selection) instead of --key panels")) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [(label, read_metrics(path)) for label, path in map(_parse_run, run)]
    if success:
        from casog.reproduce import learning_curve_figure

        try:
            learning_curve_figure(runs, out, title=title)
        except ValueError as e:
            raise typer.BadParameter(str(e), param_hint="--run") from e
        typer.echo(f"wrote {out}")
        return
    runs = [(label, [r for r in rows if r["kind"] != "curve"]) for label, rows in runs]
    colours = {label: f"C{i}" for i, label in enumerate(dict.fromkeys(label for label, _ in runs))}
    fig, axes = plt.subplots(1, len(key), figsize=(4.3 * len(key), 3.6), squeeze=False,
                             sharey=sharey)
    for ax, k in zip(axes[0], key, strict=True):
        seen = set()
        for label, rows in runs:
            held = [r for r in rows if r.get(k) is not None]
            if not held:
                continue
            # a key logged by both (A-LIX's shift) is drawn from the denser training records alone
            sparse = all(r["kind"] == "eval" for r in held)
            held = held if sparse else [r for r in held if r["kind"] == "train"]
            ax.plot([r["step"] for r in held], [r[k] for r in held], lw=1, color=colours[label], alpha=0.8,
                    marker="." if sparse else None, label=None if label in seen else label)
            seen.add(label)
            switch = next((r["step"] for r in rows if r.get("phase") == "rl"), None)
            if switch is not None and any(r.get("phase") == "pretrain" for r in rows):
                ax.axvline(switch, color="grey", lw=0.6, ls=":")
        ax.set_title(TITLES.get(k, k), fontsize=9)
        ax.set_xlabel("training step")
        if seen:
            ax.legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    typer.echo(f"wrote {out}")


if __name__ == "__main__":
    app()
