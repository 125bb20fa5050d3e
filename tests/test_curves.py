"""The learning curve (issue 30, A): ``casog train --eval-every K`` evaluates the policy being trained in
the simulator without changing the training, writes "curve" lines that the other readers skip, and
``bench/curves.py --success`` / ``casog reproduce`` draw them."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

from casog.reproduce import METHODS, learning_curve_figure, method_label
from casog.train import make_config, train
from casog.train.curve import CURVE_KIND, curve_due, read_curve
from casog.train.toy import toy_transitions

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def toy():
    return toy_transitions(n_episodes=8, steps=20, seed=0)


def _lines(run):
    return [json.loads(ln) for ln in (Path(run) / "metrics.jsonl").read_text().splitlines() if ln]


def test_curve_points_every_k_steps_at_the_end_of_imitation_and_at_the_end():
    cfg = SimpleNamespace(curve_every=4, pretrain_steps=6, total_steps=14)
    assert [s for s in range(15) if curve_due(cfg, s)] == [4, 6, 8, 12, 14]
    assert not any(curve_due(SimpleNamespace(curve_every=0, pretrain_steps=6, total_steps=14), s) for s in range(20))
    # no imitation (BCQ, w/o pretraining): no end-of-imitation point at step 0
    assert [s for s in range(12) if curve_due(SimpleNamespace(curve_every=5, pretrain_steps=0, total_steps=11), s)] \
        == [5, 10, 11]


def test_the_curve_does_not_change_the_training(toy, tmp_path):
    """The same run with and without a curve: every training and TD-evaluation line and every weight
    identical (the curve evaluates a copy, in eval mode, inside fork_rng)."""
    base = make_config("casog", "smoke")  # A-LIX on: a shift drawn from torch's RNG at every step
    curved = make_config("casog", "smoke", curve_every=4, curve_n=2)
    train(base, toy, tmp_path / "a", progress=False)
    train(curved, toy, tmp_path / "b", progress=False)
    a, b = _lines(tmp_path / "a"), _lines(tmp_path / "b")
    assert a == [x for x in b if x["kind"] != CURVE_KIND]
    for f in ("model.safetensors", "target.safetensors", "checkpoint/state.safetensors", "checkpoint/optim.safetensors"):
        ta, tb = load_file(str(tmp_path / "a" / f)), load_file(str(tmp_path / "b" / f))
        assert all(torch.equal(ta[k], tb[k]) for k in ta), f
    curve = [x for x in b if x["kind"] == CURVE_KIND]
    assert [(x["step"], x["phase"], x["selection"]) for x in curve] == [
        (s, ph, sel) for s, ph in ((4, "pretrain"), (6, "pretrain"), (8, "rl"), (12, "rl"))
        for sel in ("greedy", "controls")]
    for x in curve:
        assert x["n"] == 2 and x["seed"] == 1000 and 0 <= x["success_rate"] <= 1 and 0 <= x["torque_stop_rate"] <= 1
    # the run's last line stays its TD evaluation (what the service registers as the model's metrics)
    assert b[-1]["kind"] == "eval" and b[-1]["step"] == 12


def test_curve_points_are_the_evaluation_of_the_checkpoint_at_that_step(toy, tmp_path):
    """The point at the last step is what ``casog eval`` of the saved model gives on the curve's seed."""
    from casog.evaluate import evaluate_model

    cfg = make_config("casog", "smoke", curve_every=12, curve_n=3, curve_selections=("greedy",))
    train(cfg, toy, tmp_path, progress=False)
    [last] = [x for x in _lines(tmp_path) if x["kind"] == CURVE_KIND and x["step"] == 12]
    [seed] = evaluate_model(str(tmp_path), n=3, seeds=(1000,), device="cpu")
    assert last["success_rate"] == seed.success_rate and last["reward_mean"] == pytest.approx(seed.reward_mean)


def test_cli_eval_every_writes_the_curve(tmp_path):
    from casog.cli import app
    from casog.data.dataset import write_dataset
    from casog.demos.generate import volunteer_episodes
    from casog.demos.volunteers import VOLUNTEERS
    from casog.sim.phantom import Phantom

    ph = Phantom.default()
    data = tmp_path / "data"
    write_dataset(data, volunteer_episodes(0, ph, volunteers=VOLUNTEERS[:1], deliveries=2), [ph])
    out = tmp_path / "run"
    res = CliRunner().invoke(app, ["train", "--algo", "casog", "--preset", "smoke", "--data", str(data), "--out",
                                   str(out), "--eval-every", "6", "--eval-n", "2", "--eval-seed", "1234", "--quiet"])
    assert res.exit_code == 0, res.output
    cfg = json.loads((out / "config.json").read_text())
    assert (cfg["curve_every"], cfg["curve_n"], cfg["curve_seed"]) == (6, 2, 1234)
    curve = read_curve(_lines(out))
    assert [(x["step"], x["selection"], x["seed"]) for x in curve] == [
        (6, "greedy", 1234), (6, "controls", 1234), (12, "greedy", 1234), (12, "controls", 1234)]
    help_text = CliRunner().invoke(app, ["train", "--help"]).output
    assert "--eval-every" in help_text and "CASOG + BC term (cpu)" in help_text and "paper70" in help_text


def _bench(name):
    spec = importlib.util.spec_from_file_location(f"bench_{name}", Path(__file__).parents[1] / "bench" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _curve_rows(points, pretrain):
    return [{"step": s, "phase": "pretrain" if s <= pretrain else "rl", "kind": CURVE_KIND, "selection": sel,
             "success_rate": r, "n": 50, "seed": 1000} for s, r in points for sel in ("greedy", "controls")]


def test_bench_curves_success_draws_the_learning_curve(tmp_path):
    for name, pts in (("a", [(1000, 0.2), (2000, 0.5), (3000, 0.6)]), ("b", [(1000, 0.1), (2000, 0.7)])):
        (tmp_path / name).mkdir()
        rows = [{"step": 1000, "phase": "pretrain", "kind": "train", "imitation": 1.0}, *_curve_rows(pts, 2000)]
        (tmp_path / name / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    out = tmp_path / "curve.png"
    res = CliRunner().invoke(_bench("curves").app, ["--success", "--out", str(out), "--run", f"A={tmp_path / 'a'}",
                                                    "--run", f"B={tmp_path / 'b'}"])
    assert res.exit_code == 0, res.output
    assert out.stat().st_size > 0
    # the key panels of the same runs ignore the curve lines
    res = CliRunner().invoke(_bench("curves").app, ["--out", str(tmp_path / "k.png"), "--run", f"A={tmp_path / 'a'}",
                                                    "--key", "imitation"])
    assert res.exit_code == 0, res.output
    with pytest.raises(ValueError, match="no learning-curve"):
        learning_curve_figure([("A", [{"step": 1, "kind": "train"}])], tmp_path / "x.png")


def test_table_labels_name_what_each_preset_trains():
    assert [method_label(a, "paper") for _, a in METHODS] == [label for label, _ in METHODS]
    assert method_label("casog", "cpu") == "CASOG + BC term (cpu)"
    assert method_label("casog-no-per", "cpu") == "CASOG + BC term (cpu) w/o PER"
    assert method_label("bc", "cpu") == "BC" and method_label("cql", "cpu") == "CQL"
    assert method_label("casog", "paper70") == "CASOG as printed (70×70)"


def test_reproduce_labels_the_cpu_rows_and_draws_the_learning_curves(tmp_path):
    """``casog reproduce --preset cpu --set curve_every=K``: the table names the cpu CASOG "CASOG + BC
    term (cpu)" (BC keeps its name, Human sits after the main rows) and learning_curves.png is drawn."""
    from casog.data.dataset import write_dataset
    from casog.demos.generate import volunteer_episodes
    from casog.demos.volunteers import VOLUNTEERS
    from casog.reproduce import reproduce
    from casog.sim.phantom import Phantom

    ph = Phantom.default()
    data = tmp_path / "data"
    write_dataset(data, volunteer_episodes(0, ph, volunteers=VOLUNTEERS[:1], deliveries=2), [ph])
    tiny = {"pretrain_steps": 4, "rl_steps": 2, "batch_size": 16, "compile": False, "threads": 1, "log_every": 2,
            "eval_every": 2, "checkpoint_every": 2, "net.downsample": 4, "net.hidden": 64, "curve_every": 4,
            "curve_n": 1}
    rows = reproduce("cpu", data, tmp_path / "out", seeds=(0,), n=1, algos=("casog", "bc", "casog-no-per"),
                     device="cpu", figures=False, progress=False, overrides=tiny)
    assert [r.method for r in rows] == ["CASOG + BC term (cpu)", "BC", "Human", "CASOG + BC term (cpu) w/o PER"]
    assert "| CASOG + BC term (cpu) |" in (tmp_path / "out" / "table.md").read_text()
    assert (tmp_path / "out" / "learning_curves.png").stat().st_size > 0
