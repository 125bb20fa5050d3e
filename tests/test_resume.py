"""A run stopped at any moment and resumed from its last checkpoint computes what an uninterrupted run
computes (issue 30, B): the same metrics lines (training, TD evaluation, learning curve) and the same
final weights, optimiser moments and transition weights — across the imitation → offline-RL phase
change, with A-LIX on (S adapting), for the paper's loop and the cpu preset's switches, whether the
run was killed (an exception mid-run, as SIGKILL leaves it: the last checkpoint and lines after it)
or stopped between checkpoint boundaries (``stop_at``: the RNG states and the running sums of the
metrics line in progress come from the checkpoint)."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

from casog.train import make_config, train
from casog.train.toy import toy_transitions

torch.set_num_threads(1)

# The smoke budget with a curve (2 deliveries, greedy only) and checkpoints every 4 steps; imitation
# ends at step 6, between two checkpoints.
BASE = {"pretrain_steps": 6, "rl_steps": 8, "checkpoint_every": 4, "log_every": 2, "eval_every": 4,
        "curve_every": 4, "curve_n": 2, "curve_selections": ("greedy",)}
CONFIGS = {
    # the paper's loop: J_im + J(Q) into the encoder, J(Q) trains it in offline RL, A-LIX with J(S) in RL
    "paper": {},
    # the cpu preset's switches with A-LIX on: imitation alone trains the encoder, J(Q) after it on
    # the frozen features (phase "critic"), frozen encoder in RL, S adapting in imitation
    "cpu-alix": {"pretrain_encoder": "imitation", "rl_encoder": "frozen", "pretrain_critic": "after",
                 "pretrain_critic_steps": 4, "actor_imitation": 8.0, "alix_adapt": "encoder"},
    # the same without A-LIX: offline RL on cached features (FeatureTable) after the phase change
    "cpu": {"pretrain_encoder": "imitation", "rl_encoder": "frozen", "pretrain_critic": "after",
            "pretrain_critic_steps": 4, "actor_imitation": 8.0, "net.alix": False},
}


class Killed(Exception):
    pass


@pytest.fixture(scope="module")
def toy():
    return toy_transitions(n_episodes=8, steps=20, seed=0)


def _cfg(name):
    return make_config("casog", "smoke", {**BASE, **CONFIGS[name]})


@pytest.fixture(scope="module")
def uninterrupted(toy, tmp_path_factory):
    runs = {}

    def get(name):
        if name not in runs:
            out = tmp_path_factory.mktemp(f"full-{name}")
            train(_cfg(name), toy, out, progress=False)
            runs[name] = out
        return runs[name]

    return get


def _dataset(root):
    """Two deliveries of one volunteer on the default phantom, as a dataset folder."""
    from casog.data.dataset import write_dataset
    from casog.demos.generate import volunteer_episodes
    from casog.demos.volunteers import VOLUNTEERS
    from casog.sim.phantom import Phantom

    ph = Phantom.default()
    write_dataset(root, volunteer_episodes(0, ph, volunteers=VOLUNTEERS[:1], deliveries=2), [ph])
    return root


def _lines(run):
    return [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines() if ln]


def assert_same_run(a, b):
    """Metrics lines equal (floats to float tolerance), and every tensor of the final checkpoint
    (both networks, α, S, transition weights, RNG states) and of every optimiser."""
    la, lb = _lines(a), _lines(b)
    assert [(x["step"], x["kind"], x.get("selection")) for x in la] == [(y["step"], y["kind"], y.get("selection"))
                                                                         for y in lb]
    for x, y in zip(la, lb, strict=True):
        assert x.keys() == y.keys(), (x, y)
        for k in x:
            if isinstance(x[k], float):
                assert x[k] == pytest.approx(y[k], rel=1e-4, abs=1e-6), (x["step"], x["kind"], k)
            else:
                assert x[k] == y[k], (x["step"], k)
    for f in ("checkpoint/state.safetensors", "checkpoint/optim.safetensors", "model.safetensors",
              "target.safetensors"):
        ta, tb = load_file(str(a / f)), load_file(str(b / f))
        assert ta.keys() == tb.keys(), f
        for k in ta:
            torch.testing.assert_close(ta[k].float(), tb[k].float(), rtol=1e-5, atol=1e-6, msg=f"{f}: {k}")


@pytest.mark.parametrize("name", list(CONFIGS))
@pytest.mark.parametrize("kill_at", [6, 10])
def test_a_killed_run_resumes_to_the_uninterrupted_result(name, kill_at, toy, tmp_path, uninterrupted):
    """Killed at step 6 (the last checkpoint is step 4's, in imitation: the resumed run crosses the
    phase change) or at step 10 (after step 8's checkpoint, in offline RL), after lines past its
    checkpoint were written."""
    cfg = _cfg(name)

    def kill(step, line):
        if step == kill_at and line["kind"] == "train":
            raise Killed

    with pytest.raises(Killed):
        train(cfg, toy, tmp_path, progress=False, callback=kill)
    assert json.loads((tmp_path / "checkpoint" / "state.json").read_text())["step"] == kill_at - 2
    assert _lines(tmp_path)[-1]["step"] == kill_at  # lines past the checkpoint, dropped on resume
    resumed = train(cfg, toy, tmp_path, resume=True, progress=False)
    assert resumed.step == cfg.total_steps
    assert_same_run(uninterrupted(name), tmp_path)


@pytest.mark.parametrize("name", ["paper", "cpu-alix"])
@pytest.mark.parametrize("stop_at", [5, 6, 9])
def test_a_run_stopped_between_checkpoint_boundaries_resumes_exactly(name, stop_at, toy, tmp_path, uninterrupted):
    """``stop_at`` off the 4-step boundaries, where the RNG is not re-seeded: the checkpoint's RNG
    states carry the stream; 5 and 9 lie inside a metrics line (log_every 2), whose running sums the
    checkpoint carries; 6 is the phase change itself."""
    cfg = _cfg(name)
    part = train(cfg, toy, tmp_path, progress=False, stop_at=stop_at)
    assert part.step == stop_at
    train(cfg, toy, tmp_path, resume=True, progress=False)
    assert_same_run(uninterrupted(name), tmp_path)


def test_the_checkpoint_holds_optimisers_sampler_rng_and_curve(toy, tmp_path):
    cfg = _cfg("paper")
    train(cfg, toy, tmp_path, progress=False, stop_at=9)
    state = load_file(str(tmp_path / "checkpoint" / "state.safetensors"))
    meta = json.loads((tmp_path / "checkpoint" / "state.json").read_text())
    assert meta["step"] == 9 and set(meta["optimizers"]) == {"main", "imitation", "shift"}
    assert state["sampler.weights"].shape == (len(toy),) and (state["sampler.weights"] < cfg.per_eps2).any()
    assert torch.equal(state["rng.cpu"], torch.get_rng_state())  # the state the next step would draw from
    assert meta["running_count"] == 1 and any(k.startswith("running.") for k in state)
    assert [(p["step"], p["phase"]) for p in meta["curve"]] == [(4, "pretrain"), (6, "pretrain"), (8, "rl")]


def test_cli_resume_continues_a_stopped_run(toy, tmp_path, uninterrupted):
    """``casog train --resume`` takes the run's saved config and finishes it as train() would."""
    from casog.cli import app

    data = _dataset(tmp_path / "data")
    overrides = [x for k, v in {**BASE, "curve_selections": "greedy"}.items() for x in ("--set", f"{k}={v}")]
    args = ["train", "--algo", "casog", "--preset", "smoke", "--data", str(data), "--quiet", *overrides]
    runner = CliRunner()
    res = runner.invoke(app, [*args, "--out", str(tmp_path / "full")])
    assert res.exit_code == 0, res.output
    train(_cfg("paper"), data, tmp_path / "part", progress=False, stop_at=6)
    res = runner.invoke(app, ["train", "--algo", "casog", "--data", str(data), "--out", str(tmp_path / "part"),
                              "--resume", "--quiet"])
    assert res.exit_code == 0, res.output
    assert_same_run(tmp_path / "full", tmp_path / "part")


def test_reproduce_continues_a_killed_run(tmp_path):
    """``casog reproduce`` resumes a (method, seed) run that has a checkpoint and no "done" marker."""
    from casog.reproduce import reproduce

    data = _dataset(tmp_path / "data")
    overrides = {**BASE, "curve_selections": ("greedy",)}
    kw = dict(seeds=(0,), n=1, algos=("casog",), device="cpu", figures=False, progress=False, overrides=overrides)
    reproduce("smoke", data, tmp_path / "a", **kw)
    cfg = make_config("casog", "smoke", {"seed": 0, "device": "cpu", **overrides})
    train(cfg, data, tmp_path / "b" / "runs" / "casog-s0", progress=False, stop_at=10)
    reproduce("smoke", data, tmp_path / "b", **kw)
    assert_same_run(tmp_path / "a" / "runs" / "casog-s0", tmp_path / "b" / "runs" / "casog-s0")


@pytest.mark.parametrize("name", ["paper", "cpu"])
def test_the_end_of_imitation_network_is_kept_as_a_model_folder(name, toy, tmp_path, uninterrupted):
    """``RUN/pretrained`` is the network as imitation left it (what a run stopped there saved), loadable
    as a policy: the end-of-imitation row of a table is the same run's."""
    from casog.train import load_policy

    cfg = _cfg(name)
    train(cfg, toy, tmp_path, progress=False, stop_at=cfg.pretrain_steps)
    kept, stopped = (load_file(str(p / "model.safetensors")) for p in (uninterrupted(name) / "pretrained", tmp_path))
    assert kept.keys() == stopped.keys() and all(torch.equal(kept[k], stopped[k]) for k in kept)
    assert load_policy(uninterrupted(name) / "pretrained").cfg.pretrain_steps == cfg.pretrain_steps
    # BC, whose whole run is imitation, keeps none
    bc = train(make_config("bc", "smoke"), toy, tmp_path / "bc", progress=False)
    assert not (bc.out / "pretrained").exists()
