"""`casog reproduce --preset smoke`: every method trains, is evaluated, the table and figures are
written; a rerun skips finished (method, seed) results."""

from __future__ import annotations

from pathlib import Path

import pytest

from casog.demos.generate import generate_dataset
from casog.reproduce import METHODS, reproduce


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> Path:
    """The synthetic volunteers' dataset (seed 0), generated once for this module."""
    data = tmp_path_factory.mktemp("reproduce") / "data"
    generate_dataset(data, seed=0)
    return data


@pytest.fixture(scope="module")
def smoke_reproduction(demos: Path, tmp_path_factory) -> tuple[Path, list]:
    """One sequential ``reproduce --preset smoke`` of every method (seed 0, 4 deliveries each), in this
    process: the end-to-end test reads it, and the --jobs test compares its worker processes against it."""
    out = tmp_path_factory.mktemp("reproduce") / "out"
    rows = reproduce("smoke", demos, out, seeds=(0,), n=4, device="cpu", progress=False)
    return out, rows


@pytest.mark.slow
def test_reproduce_smoke_end_to_end_and_resumable(demos, smoke_reproduction):
    data, (out, rows) = demos, smoke_reproduction
    assert [r.method for r in rows] == [m for m, _ in METHODS[:4]] + ["Human"] + [m for m, _ in METHODS[4:]]
    human = rows[4]
    assert human.success[0] == pytest.approx(1.0) and human.reward_mean[0] > 100
    for name in ("table.md", "table.csv", "td_curves.png", "td_train_valid.png", "td_by_tip.png", "diagnosis.png"):
        assert (out / name).stat().st_size > 0
    results = sorted((out / "results").glob("*.json"))
    assert len(results) == len(METHODS)
    stamps = {p: p.stat().st_mtime_ns for p in results}
    table = (out / "table.md").read_text()
    again = reproduce("smoke", data, out, seeds=(0,), n=4, device="cpu", figures=False, progress=False)
    assert {p: p.stat().st_mtime_ns for p in results} == stamps  # nothing re-run
    assert (out / "table.md").read_text() == table and again == rows


def test_reproduce_jobs_runs_in_worker_processes_and_gives_the_same_results(demos, smoke_reproduction, tmp_path):
    """--jobs 2: the (method, seed) runs train in two spawned processes (three runs, so one process runs
    two after each other); their results equal the sequential reproduction's (same seeds, CPU), and the
    table reads them back."""
    import json

    seq_out, seq_rows = smoke_reproduction
    algos = ("bc", "bcq", "cql")
    par = reproduce("smoke", demos, tmp_path / "par", seeds=(0,), n=4, algos=algos, jobs=2, device="cpu",
                    figures=False, progress=False)
    names = sorted(p.name for p in (tmp_path / "par" / "results").glob("*.json"))
    assert names == ["bc-s0.json", "bcq-s0.json", "cql-s0.json"]
    for name in names:
        a, b = (json.loads((d / "results" / name).read_text()) for d in (seq_out, tmp_path / "par"))
        a.pop("training_hours"), b.pop("training_hours")  # an EvalReport each, with its run's hours
        assert a == b and [len(r["deliveries"]) for r in a["per_seed"]] == [4]
    labels = {label for label, algo in METHODS if algo in algos} | {"Human"}
    assert [r.method for r in par] == [r.method for r in seq_rows if r.method in labels]
    assert [r.success for r in par] == [r.success for r in seq_rows if r.method in labels]


def test_results_are_eval_reports_and_older_result_files_still_read(tmp_path):
    """results/*.json are EvalReports (the one evaluation schema); files from before (a SeedResult's
    fields + "hours") are read too, so a reproduction resumed across the change keeps its runs."""
    import json
    from dataclasses import asdict

    from casog.evaluate import EvalReport, SimDelivery, summarise_seed
    from casog.reproduce import _load_result, _save_result

    result = summarise_seed(3, [SimDelivery(3, True, "success", 40, 2, 120.0), SimDelivery(3, False, "torque", 9, 0, -90.0)])
    _save_result(tmp_path / "new.json", result, 0.25)
    report = EvalReport.from_dict(json.loads((tmp_path / "new.json").read_text()))
    assert report.per_seed == [result] and report.training_hours == 0.25 and report.torque_stop_rate == 0.5
    assert _load_result(tmp_path / "new.json") == (result, 0.25)
    (tmp_path / "old.json").write_text(json.dumps(asdict(result) | {"hours": 0.25}))
    assert _load_result(tmp_path / "old.json") == (result, 0.25)
