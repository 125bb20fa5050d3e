"""`casog reproduce --preset smoke`: every method trains, is evaluated, the table and figures are
written; a rerun skips finished (method, seed) results."""

from __future__ import annotations

import pytest

from casog.demos.generate import generate_dataset
from casog.reproduce import METHODS, reproduce


@pytest.mark.slow
def test_reproduce_smoke_end_to_end_and_resumable(tmp_path):
    data = tmp_path / "data"
    generate_dataset(data, seed=0)
    out = tmp_path / "out"
    rows = reproduce("smoke", data, out, seeds=(0,), n=4, device="cpu", progress=False)
    assert [r.method for r in rows] == [m for m, _ in METHODS[:4]] + ["Human"] + [m for m, _ in METHODS[4:]]
    human = rows[4]
    assert human.success[0] == pytest.approx(1.0) and human.reward_mean[0] > 100
    for name in ("table.md", "table.csv", "td_curves.png", "td_train_valid.png", "td_by_tip.png"):
        assert (out / name).stat().st_size > 0
    results = sorted((out / "results").glob("*.json"))
    assert len(results) == len(METHODS)
    stamps = {p: p.stat().st_mtime_ns for p in results}
    table = (out / "table.md").read_text()
    again = reproduce("smoke", data, out, seeds=(0,), n=4, device="cpu", figures=False, progress=False)
    assert {p: p.stat().st_mtime_ns for p in results} == stamps  # nothing re-run
    assert (out / "table.md").read_text() == table and again == rows


def test_reproduce_jobs_runs_in_worker_processes_and_gives_the_same_results(tmp_path):
    """--jobs 2: the (method, seed) runs train in two spawned processes; their results equal a
    sequential reproduction's (same seeds, CPU), and the table reads them back."""
    import json

    data = tmp_path / "data"
    generate_dataset(data, seed=0)
    kw = dict(seeds=(0, 1), n=2, algos=("bc", "cql"), device="cpu", figures=False, progress=False)
    seq = reproduce("smoke", data, tmp_path / "seq", jobs=1, **kw)
    par = reproduce("smoke", data, tmp_path / "par", jobs=2, **kw)
    names = sorted(p.name for p in (tmp_path / "par" / "results").glob("*.json"))
    assert names == ["bc-s0.json", "bc-s1.json", "cql-s0.json", "cql-s1.json"]
    for name in names:
        a, b = (json.loads((tmp_path / d / "results" / name).read_text()) for d in ("seq", "par"))
        a.pop("hours"), b.pop("hours")
        assert a == b
    assert [r.success for r in seq] == [r.success for r in par]
