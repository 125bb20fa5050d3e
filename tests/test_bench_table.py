"""bench/table.py's outcome shares and figure: how each row's deliveries ended."""

import importlib.util
from pathlib import Path

from casog.evaluate import SeedResult, SimDelivery

spec = importlib.util.spec_from_file_location("bench_table", Path(__file__).parents[1] / "bench" / "table.py")
table = importlib.util.module_from_spec(spec)
spec.loader.exec_module(table)


def _result(seed, outcomes):
    deliveries = [SimDelivery(seed, o == "success", o, 10, 1, 0.0) for o in outcomes]
    return SeedResult(seed, sum(d.success for d in deliveries) / len(deliveries), 1.0, 0.0, 0.0, 0.0, deliveries)


def test_outcome_shares_pool_every_seeds_deliveries():
    shares = table.outcome_shares([_result(1, ["success", "truncated", "success"]), _result(2, ["exit"])])
    assert shares == {"success": 0.5, "truncated": 0.25, "torque": 0.0, "exit": 0.25}
    assert table.outcome_shares([]) == {}


def test_outcomes_figure_writes_a_png(tmp_path):
    shares = table.outcome_shares([_result(1, ["success", "torque"])])
    path = tmp_path / "figs" / "outcomes.png"
    table.outcomes_figure([("CASOG", shares, {}), ("BC", shares, shares)], path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
