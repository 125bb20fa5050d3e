"""bench/table.py's outcome shares and figure (how each row's deliveries ended), and bench/argmax.py's
per-control mode of the gamepad's controls (the library's, pinned in tests/test_trainer.py)."""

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
    table.outcomes_figure([("CASOG", {"greedy": shares, "sampled": {}}),
                           ("BC", {"greedy": shares, "sampled": shares, "controls": shares})], path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_argmax_script_decodes_with_the_librarys_per_control_mode():
    import torch

    from casog.train.policy import controls_mode

    argmax = _bench("argmax")
    p = np.random.default_rng(0).dirichlet(np.ones(10) * 0.3, size=64).astype(np.float32)
    assert argmax.controls_mode(p).tolist() == controls_mode(torch.from_numpy(p)).tolist()
