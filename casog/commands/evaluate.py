"""``casog eval MODEL``: the paper's evaluation protocol in the simulator."""

from __future__ import annotations

import json
import sys
import traceback
from dataclasses import dataclass
from pathlib import Path

import typer

from casog.commands import SELECTION_HELP, selection_of

PLAN_KEYS = {"json", "n", "seeds", "selection", "phantoms", "phantoms_from"}
MAX_PLAN_BYTES = 1 << 20
MAX_PLAN_ENTRIES = 64


@dataclass(frozen=True)
class Evaluation:
    """One evaluation of the model: N deliveries per seed (and phantom, and target) with one selection."""

    n: int
    seeds: list[int]
    selection: str
    phantoms: str | None
    phantoms_from: list[Path]
    json_out: Path | None


def _seeds(text: str, hint: str) -> list[int]:
    try:
        return [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise typer.BadParameter(f"comma-separated integers, not {text!r}", param_hint=hint) from None


def _checked(ev: Evaluation, hint: str | None = None) -> Evaluation:
    """``ev`` if it can run; ``hint`` names a plan entry (the options' own names otherwise)."""
    if ev.phantoms is not None and ev.phantoms_from:
        raise typer.BadParameter("give --phantoms or --phantoms-from, not both", param_hint=hint or "--phantoms-from")
    if ev.n < 1 or not ev.seeds:
        raise typer.BadParameter("at least one delivery and one seed", param_hint=hint or "--n/--seeds")
    return ev


def read_plan(path: Path, default: Evaluation) -> list[Evaluation]:
    """``--plan``: a JSON list of evaluations, each an object with ``json`` (where its report goes) and any
    of ``n``, ``seeds`` (a list or "0,1"), ``selection``, ``phantoms`` and ``phantoms_from`` (a list of
    paths); what an entry leaves out is the command line's. Checked whole before anything runs."""
    hint = "--plan"
    try:
        if path.stat().st_size > MAX_PLAN_BYTES:
            raise typer.BadParameter(f"{path}: over {MAX_PLAN_BYTES} bytes", param_hint=hint)
        entries = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise typer.BadParameter(f"{path}: {e}", param_hint=hint) from None
    if not isinstance(entries, list) or not 0 < len(entries) <= MAX_PLAN_ENTRIES:
        raise typer.BadParameter(f"{path}: a list of 1 to {MAX_PLAN_ENTRIES} evaluations", param_hint=hint)
    plan = []
    for i, e in enumerate(entries):
        where = f"{hint} entry {i}"
        if not isinstance(e, dict) or not isinstance(e.get("json"), str) or set(e) - PLAN_KEYS:
            raise typer.BadParameter(f"an object with 'json' (a path) and only {sorted(PLAN_KEYS)}",
                                     param_hint=where)
        seeds = e.get("seeds", default.seeds)
        if isinstance(seeds, str):
            seeds = _seeds(seeds, where)
        phantoms, from_ = e.get("phantoms", default.phantoms), e.get("phantoms_from", default.phantoms_from)
        n = e.get("n", default.n)
        if (not isinstance(seeds, list) or not all(type(s) is int for s in seeds) or type(n) is not int
                or not (phantoms is None or isinstance(phantoms, str))
                or not isinstance(from_, list) or not all(isinstance(p, str | Path) for p in from_)):
            raise typer.BadParameter("n: an integer, seeds: integers, phantoms: a string, phantoms_from: paths",
                                     param_hint=where)
        plan.append(_checked(Evaluation(n, seeds, selection_of(e.get("selection", default.selection), False),
                                        phantoms, [Path(p) for p in from_], Path(e["json"])), where))
    return plan


def _run(model: Path, ev: Evaluation, device: str) -> None:
    from casog.evaluate import EvalReport, evaluate_model, format_results, generated_phantoms, table_row
    from casog.evaluate import phantoms_from as read_phantoms_from
    from casog.files import atomic_write_text
    from casog.sim.phantom_sets import parse_phantom_seeds

    try:
        phantom_list = None if ev.phantoms is None else generated_phantoms(parse_phantom_seeds(ev.phantoms))
    except ValueError as e:
        raise typer.BadParameter(str(e), param_hint="--phantoms") from None
    if ev.phantoms_from:
        try:
            phantom_list = read_phantoms_from(ev.phantoms_from)
        except (OSError, ValueError) as e:
            raise typer.BadParameter(str(e), param_hint="--phantoms-from") from None
    results = evaluate_model(str(model), n=ev.n, seeds=ev.seeds, device=device, selection=ev.selection,
                             phantoms=phantom_list)
    typer.echo(format_results([table_row(model.name, results)]))
    if ev.json_out is not None:
        atomic_write_text(ev.json_out, EvalReport.of(results, selection=ev.selection).to_json())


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
    plan: Path | None = typer.Option(
        None, "--plan", help="Several evaluations in this one process (torch started and the model read once): "
        "a JSON list of objects, each with 'json' (where its report goes) and any of 'n', 'seeds', "
        "'selection', 'phantoms', 'phantoms_from' (a list); what one leaves out is taken from the options "
        "above. Each report is written as its evaluation ends; one that fails is said on stderr, the rest "
        "still run, and the exit status is 1. What the service's worker runs after training."),
) -> None:
    """Run N deliveries per seed with the model's policy (greedy by default); print the results-table row."""
    if device == "auto":
        from casog.train.runtime import resolve_device

        device = str(resolve_device(device))
    default = _checked(Evaluation(n, _seeds(seeds, "--seeds"), selection_of(selection, sample), phantoms,
                                  list(phantoms_from or []), json_out))
    if plan is None:
        _run(model, default, device)
        return
    if json_out is not None:
        raise typer.BadParameter("with --plan each evaluation names its own 'json'", param_hint="--json")
    failed = 0
    for i, ev in enumerate(read_plan(plan, default)):
        try:
            _run(model, ev, device)
        except Exception as e:  # the others still run; the caller reads which reports exist
            failed += 1
            print(f"evaluation {i} ({ev.json_out}) failed: {type(e).__name__}: {e}", file=sys.stderr, flush=True)
            traceback.print_exc(file=sys.stderr)
    if failed:
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    app.command("eval")(eval_command)
