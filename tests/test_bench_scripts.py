"""bench/table.py's outcome shares and figure (how each row's deliveries ended), and bench/argmax.py's
per-control mode of the gamepad's controls."""

import importlib.util
from pathlib import Path

import numpy as np

from casog.evaluate import SeedResult, SimDelivery


def _bench(name):
    """A script of bench/ as a module (bench/ is not a package)."""
    spec = importlib.util.spec_from_file_location(f"bench_{name}", Path(__file__).parents[1] / "bench" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


table = _bench("table")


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


def test_per_control_mode_rotates_where_most_of_the_translations_mass_rotates():
    argmax = _bench("argmax")
    #          forward: none  sCW   fCW   sCCW  fCCW | backward: none  sCW   fCW  sCCW fCCW
    p = np.array([[0.30, 0.20, 0.10, 0.05, 0.05, 0.25, 0.05, 0.0, 0.0, 0.0],   # joint mode: forward
                  [0.60, 0.05, 0.05, 0.05, 0.05, 0.05, 0.05, 0.05, 0.05, 0.0],  # forward, little rotation
                  [0.10, 0.0, 0.0, 0.0, 0.0, 0.20, 0.10, 0.05, 0.25, 0.30]]) # backward, CCW, fast
    assert p.argmax(-1).tolist() == [0, 0, 9]
    # row 0: forward 0.7 > 0.3; rotating 0.4 > 0.3; CW 0.3 > CCW 0.1; slow 0.2 > fast 0.1 -> forward_slow_cw
    # row 1: rotating 0.2 < 0.6 -> forward; row 2: backward 0.9; rotating 0.7 > 0.2; CCW 0.55 > CW 0.15; fast
    assert argmax.controls_mode(p).tolist() == [1, 0, 9]
