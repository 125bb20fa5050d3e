"""The trainer, checkpoints, policy object, TD errors and CLI: one harness for every algorithm, plus
the properties that matter — gradient routing, the l2 bound, frozen weights in pretraining, a
save/load round trip with the same actions, exact resume, and learning a toy task."""

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

from casog.algos import loss_dict
from casog.algos import losses as L
from casog.nets import NetConfig
from casog.train import ALGOS, load_policy, make_config, td_errors, train
from casog.train import checkpoint as ck
from casog.train.data import DeviceData, FeatureTable
from casog.train.policy import controls_mode
from casog.train.runtime import resolve_precision
from casog.train.toy import right_actions, toy_transitions
from casog.train.trainer import build_algorithm

torch.set_num_threads(1)
CPU = torch.device("cpu")


@pytest.fixture(scope="module")
def toy():
    return toy_transitions(n_episodes=8, steps=20, seed=0)


def _batch(cfg, toy, n=16, seed=0):
    torch.manual_seed(seed)
    algo = build_algorithm(cfg, CPU)
    data = DeviceData(toy, CPU, algo.net.cfg)
    return algo, data.batch(torch.randint(len(data), (n,)))


def _grads(params):
    return [p.grad for p in params]


def test_policy_gradient_reaches_encoder_only_in_pretraining(toy):
    cfg = make_config("casog", "smoke")
    algo, b = _batch(cfg, toy)
    enc = list(algo.net.encoder.convs.parameters())

    loss, _, _ = algo.compute(b, "rl")
    loss.actor.backward(retain_graph=True)
    assert all(g is None or g.abs().max() == 0 for g in _grads(enc))  # J(π) never reaches the encoder
    assert any(g is not None and g.abs().max() > 0 for g in _grads(algo.net.policy.parameters()))
    algo.net.zero_grad(set_to_none=True)
    loss.critic.backward()
    assert all(g is not None and g.abs().max() > 0 for g in _grads(enc))  # J(Q) does
    assert all(g is None for g in _grads(algo.net.policy.parameters()))  # J(Q) leaves π alone

    algo.net.zero_grad(set_to_none=True)
    loss, _, _ = algo.compute(b, "pretrain")
    loss.imitation.backward()
    assert all(g is not None and g.abs().max() > 0 for g in _grads(enc))  # J_im trains the encoder


@pytest.mark.parametrize("phase", ["critic", "rl"])
def test_logsumexp_pessimism_is_cqls_term_on_each_critic(toy, phase):
    cfg = make_config("casog", "smoke", pessimism_value="logsumexp")
    algo, b = _batch(cfg, toy)
    loss, _, _ = algo.compute(b, phase)
    with torch.no_grad():
        q = algo.net.q_values(algo.encode(b, False)[1])[:, : len(b)]  # (E, B, A) at o_t
    assert loss.pessimism.item() == pytest.approx(L.cql_conservative_term(q, b.action).item(), rel=1e-4)
    ours = make_config("casog", "smoke")  # the default compares with π(o)ᵀQ_i(o): another value
    assert build_algorithm(ours, CPU).compute(b, phase)[0].pessimism.item() != pytest.approx(loss.pessimism.item())
    with pytest.raises(ValueError, match="conservative"):
        make_config("casog", "smoke", pessimism_value="logsumexp", pessimism_sign="printed")


def test_l2_bound_holds_after_every_critic_step(toy):
    cfg = make_config("casog", "smoke", q_l2_bound=0.5)
    algo, b = _batch(cfg, toy)
    for phase in ("pretrain", "rl"):
        algo.update(b, phase)
        for w in algo.net.q.weights:
            assert (w.flatten(1).norm(dim=1) <= 0.5 + 1e-5).all()


def test_target_is_ema_of_encoder_and_q(toy):
    cfg = make_config("casog", "smoke")
    algo, b = _batch(cfg, toy)
    before = {k: v.clone() for k, v in algo.target.state_dict().items()}
    algo.update(b, "rl")
    online = algo.net.state_dict()
    for k, v in algo.target.state_dict().items():
        if k.startswith("policy.") or "shift_param" in k:
            assert torch.equal(v, before[k])
        else:
            torch.testing.assert_close(v, 0.95 * before[k] + 0.05 * online[k])


def test_alpha_and_shift_frozen_in_pretraining_and_learned_in_rl(toy):
    cfg = make_config("casog", "smoke")
    algo, b = _batch(cfg, toy)
    a0, s0 = algo.alpha.item(), algo.net.alix.shift_range.item()
    loss, td = algo.update(b, "pretrain")
    assert td is None and loss.shift_loss is None and loss.actor is None
    assert algo.alpha.item() == a0 and algo.net.alix.shift_range.item() == s0
    loss, td = algo.update(b, "rl")
    assert td.shape == (16,) and loss.imitation is None
    assert algo.alpha.item() != a0 and algo.net.alix.shift_range.item() != s0
    assert set(loss_dict(loss)) >= {"critic", "actor", "alpha_loss", "entropy", "nd", "shift", "shift_loss"}


@pytest.mark.parametrize("algo", ALGOS)
def test_every_algorithm_trains_saves_and_acts(algo, toy, tmp_path):
    cfg = make_config(algo, "smoke")
    r = train(cfg, toy, tmp_path, progress=False)
    assert r.step == cfg.total_steps
    for f in ("model.safetensors", "config.json", "metrics.jsonl", "checkpoint/state.json"):
        assert (tmp_path / f).exists()
    lines = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert lines == r.metrics
    train_lines = [m for m in lines if m["kind"] == "train"]
    assert {m["phase"] for m in train_lines} == ({"pretrain", "rl"} if cfg.pretrain_steps and cfg.rl_steps
                                                 else {"pretrain"} if cfg.pretrain_steps else {"rl"})
    assert all(np.isfinite(v) for m in lines for v in m.values() if isinstance(v, float))
    evals = [m for m in lines if m["kind"] == "eval"]
    assert evals and (("td_train" in evals[-1]) == (algo != "bc"))
    policy = load_policy(tmp_path)
    obs = np.zeros((3, 2, 140, 140), dtype=np.uint8)
    a, p = policy.act_batch(obs)
    assert a.shape == (3,) and p.shape == (3, 10) and np.allclose(p.sum(1), 1, atol=1e-5)


def test_per_weights_frozen_in_pretraining_and_updated_in_rl(toy, tmp_path):
    cfg = make_config("casog", "smoke", rl_steps=0, checkpoint_every=2)
    train(cfg, toy, tmp_path / "pre", progress=False)
    w = load_file(str(tmp_path / "pre" / "checkpoint" / "state.safetensors"))["sampler.weights"]
    assert torch.equal(w, torch.full_like(w, 20.0))
    train(make_config("casog", "smoke"), toy, tmp_path / "rl", progress=False)
    w = load_file(str(tmp_path / "rl" / "checkpoint" / "state.safetensors"))["sampler.weights"]
    assert (w < 20.0).any() and (w >= 1.0).all()


def test_save_load_round_trip_gives_same_actions(toy, tmp_path):
    cfg = make_config("casog", "smoke")
    train(cfg, toy, tmp_path, progress=False)
    rng = np.random.default_rng(1)
    obs = (rng.random((5, 2, 140, 140)) < 0.2).astype(np.uint8)
    prev = (rng.random((5, 2, 140, 140)) < 0.2).astype(np.uint8)
    pa = np.array([10, 0, 3, 9, 5])
    p1, p2 = load_policy(tmp_path), load_policy(tmp_path)
    a1, q1 = p1.act_batch(obs, prev, pa)
    a2, q2 = p2.act_batch(obs, prev, pa)
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_array_equal(q1, q2)
    # the policy is the trained net in eval mode, and single-env acting agrees with the batch
    algo = build_algorithm(resolve_precision(cfg, CPU), CPU)  # the precision the run trained with
    algo.net.load_state_dict(load_file(str(tmp_path / "model.safetensors")))
    algo.net.eval()
    with torch.no_grad():
        feat = algo.net.features(algo.net.preprocess(torch.from_numpy(obs), torch.from_numpy(prev)),
                                 torch.from_numpy(pa))
        ref = algo.action_probs(algo.net, feat).numpy()
    np.testing.assert_allclose(q1, ref, rtol=1e-5, atol=1e-6)
    a, p = p1.act(obs[2], prev[2], 3)
    assert a == a1[2] and np.allclose(p, q1[2], atol=1e-6)
    a0, _ = p1.act(obs[0])  # first step: o_0 = o_1, a_0 = start token
    assert a0 == p1.act_batch(obs[:1], obs[:1], [10])[0][0]
    sampler = load_policy(tmp_path, selection="sampled", seed=0)
    draws = np.stack([sampler.act_batch(obs, prev, pa)[0] for _ in range(30)])
    assert draws.min() >= 0 and draws.max() < 10
    per_control = load_policy(tmp_path, selection="controls")
    a3, q3 = per_control.act_batch(obs, prev, pa)
    np.testing.assert_array_equal(a3, controls_mode(torch.from_numpy(q3)).numpy())
    with pytest.raises(ValueError, match="selection"):
        load_policy(tmp_path, selection="argmax")


def test_per_control_mode_picks_each_control_by_its_own_marginal():
    #                forward: none  sCW   fCW   sCCW  fCCW | backward: none  sCW   fCW  sCCW fCCW
    p = torch.tensor([[0.30, 0.20, 0.10, 0.05, 0.05, 0.25, 0.05, 0.0, 0.0, 0.0],   # joint mode: forward
                      [0.60, 0.05, 0.05, 0.05, 0.05, 0.05, 0.05, 0.05, 0.05, 0.0],  # forward, little rotation
                      [0.10, 0.0, 0.0, 0.0, 0.0, 0.20, 0.10, 0.05, 0.25, 0.30]])  # backward, CCW, fast
    assert p.argmax(-1).tolist() == [0, 0, 9]
    # row 0: forward 0.7 > 0.3; rotating 0.4 > 0.3; CW 0.3 > CCW 0.1; slow 0.2 > fast 0.1 -> forward_slow_cw
    # row 1: rotating 0.2 < 0.6 -> forward; row 2: backward 0.9; rotating 0.7 > 0.2; CCW 0.55 > CW 0.15; fast
    assert controls_mode(p).tolist() == [1, 0, 9]
    # ties keep the simpler control: no rotation at equal mass, the first direction and speed
    assert controls_mode(torch.tensor([[0.5, 0.125, 0.125, 0.125, 0.125, 0, 0, 0, 0, 0]])).tolist() == [0]


def test_resume_continues_to_the_same_result(toy, tmp_path):
    cfg = make_config("casog", "smoke", pretrain_steps=6, rl_steps=10, checkpoint_every=4)
    train(cfg, toy, tmp_path / "full", progress=False)
    part = train(cfg, toy, tmp_path / "part", progress=False, stop_at=8)
    assert part.step == 8
    resumed = train(cfg, toy, tmp_path / "part", resume=True, progress=False)
    assert resumed.step == 16
    a = load_file(str(tmp_path / "full" / "checkpoint" / "state.safetensors"))
    b = load_file(str(tmp_path / "part" / "checkpoint" / "state.safetensors"))
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=k)
    full_lines = (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()
    part_lines = (tmp_path / "part" / "metrics.jsonl").read_text().splitlines()
    assert len(full_lines) == len(part_lines)
    for x, y in zip(full_lines, part_lines, strict=True):
        x, y = json.loads(x), json.loads(y)
        assert x.keys() == y.keys() and x["step"] == y["step"]
        for k in x:
            if isinstance(x[k], float):
                assert x[k] == pytest.approx(y[k], rel=1e-4, abs=1e-6), k


def test_resume_keeps_the_moments_and_takes_the_configs_learning_rates(toy, tmp_path):
    # A branch off a checkpoint (bench/pilot.py --from) may change lr_actor: the resumed run must train
    # at the new rate with the saved Adam moments (Optimizer.load_state_dict alone restores the old rate).
    cfg = make_config("casog", "smoke", pretrain_steps=6, rl_steps=4, checkpoint_every=2)
    train(cfg, toy, tmp_path / "a", progress=False, stop_at=8)
    meta, _, optim = ck.load_checkpoint(tmp_path / "a", CPU)
    algo = build_algorithm(dataclasses.replace(cfg, lr_actor=2.5e-4, lr_critic=1e-3), CPU)
    ck.load_optimizer("main", algo.optimizer, optim, meta["optimizers"]["main"])
    lrs = {g["name"]: g["lr"] for g in algo.optimizer.param_groups}
    assert (lrs["actor"], lrs["critic"], lrs["encoder"]) == (2.5e-4, 1e-3, cfg.lr_encoder)
    moments = {int(k.split("/")[1]): v for k, v in optim.items() if k.startswith("main/") and k.endswith("/exp_avg")}
    assert moments
    state = algo.optimizer.state_dict()["state"]
    for pid, v in moments.items():
        torch.testing.assert_close(state[pid]["exp_avg"], v)
    # End to end, as a branch does it: the copy's saved config (which a resume runs) gets another rate.
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    saved = json.loads((tmp_path / "b" / "config.json").read_text())
    (tmp_path / "b" / "config.json").write_text(json.dumps({**saved, "lr_actor": 1e-2}))
    for r in ("a", "b"):
        train(cfg, toy, tmp_path / r, resume=True, progress=False)
    a, b = (load_file(str(tmp_path / r / "model.safetensors")) for r in ("a", "b"))
    assert any(not torch.equal(a[k], b[k]) for k in a)


def _accuracy(model_dir, t):
    policy = load_policy(model_dir)
    data = DeviceData(t, CPU)
    b = data.batch(torch.arange(len(t)))
    obs, prev = b.x[:, :2].to(torch.uint8), b.x[:, 2:].to(torch.uint8)
    a, _ = policy.act_batch(obs, prev, b.prev_action)
    return float((a == right_actions(t)).mean())


def test_bc_learns_the_toy_task(tmp_path):
    t = toy_transitions(n_episodes=12, steps=25, seed=3, p_correct=0.7)
    cfg = make_config("bc", "smoke", pretrain_steps=200, batch_size=32, lr_imitation=3e-3, lr_encoder=1e-3,
                      eval_every=50, log_every=50, checkpoint_every=200)
    train(cfg, t, tmp_path, progress=False)
    test = toy_transitions(n_episodes=4, steps=25, seed=99)
    assert _accuracy(tmp_path, test) > 0.8  # chance: 0.1


def test_casog_learns_the_toy_task(tmp_path):
    t = toy_transitions(n_episodes=12, steps=25, seed=4, p_correct=0.5)
    # A small initial A-LIX shift: at the smoke preset's 35×35 input the last feature map is 4×4, and
    # the default 1.25-pixel shifts there hide the quadrant for a few hundred steps.
    cfg = make_config("casog", "smoke", pretrain_steps=200, rl_steps=50, batch_size=32, lr_imitation=3e-3,
                      lr_actor=3e-3, lr_encoder=1e-3, lr_critic=1e-3, eval_every=250, log_every=50,
                      checkpoint_every=250, **{"net.shift_init": 0.3})
    train(cfg, t, tmp_path, progress=False)
    test = toy_transitions(n_episodes=4, steps=25, seed=98)
    assert _accuracy(tmp_path, test) > 0.7


def test_casog_beats_its_behaviour_from_the_reward(tmp_path):
    """The behaviour's mode is a wrong habit (50 %, the right action 30 %): imitation alone learns the
    habit, so a greedy accuracy well above the behaviour's (0.30 + 0.2·0.1 = 0.32) needs the critic,
    the pessimism that keeps both data actions in play and the actor following Q — a regression in
    any of them fails here."""
    t = toy_transitions(n_episodes=16, steps=25, seed=5, p_correct=0.3, p_habit=0.5)
    cfg = make_config("casog", "smoke", pretrain_steps=100, rl_steps=600, batch_size=32, lr_imitation=3e-3,
                      lr_actor=3e-3, lr_encoder=1e-3, lr_critic=1e-3, eval_every=700, log_every=100,
                      checkpoint_every=700, **{"net.shift_init": 0.3})
    train(cfg, t, tmp_path, progress=False)
    test = toy_transitions(n_episodes=4, steps=25, seed=97)
    assert _accuracy(tmp_path, test) > 0.8  # imitation alone: 0.0 (it learns the habit)


def test_td_errors_match_the_trainer(toy, tmp_path):
    cfg = make_config("casog", "smoke")
    r = train(cfg, toy, tmp_path, progress=False)
    td = td_errors(tmp_path, toy, device="cpu")
    assert td.shape == (len(toy),) and td.dtype == np.float32 and (td >= 0).all()
    assert td.mean() == pytest.approx(r.metrics[-1]["td_train"], rel=1e-4)
    signed = td_errors(tmp_path, toy, device="cpu", absolute=False)
    np.testing.assert_allclose(np.abs(signed), td, rtol=1e-6)
    train(make_config("bc", "smoke"), toy, tmp_path / "bc", progress=False)
    with pytest.raises(ValueError, match="no Q-function"):
        td_errors(tmp_path / "bc", toy)


def test_bc_uses_successful_episodes_and_keeps_best_validation_model(toy, tmp_path):
    cfg = make_config("bc", "smoke", pretrain_steps=8, eval_every=2, log_every=2, checkpoint_every=8)
    r = train(cfg, toy, tmp_path, progress=False)
    evals = [m for m in r.metrics if m["kind"] == "eval"]
    assert [m["best_valid_nll"] for m in evals] == list(np.minimum.accumulate([m["valid_nll"] for m in evals]))
    with pytest.raises(ValueError, match="successful_only"):
        train(cfg, dataclasses.replace(toy, episode_success=None), tmp_path / "x", progress=False)


def test_config_overrides_and_presets():
    cfg = make_config("casog-no-pretrain", "paper")
    assert (cfg.pretrain_steps, cfg.rl_steps) == (0, 90_000)
    cfg = make_config("casog", "paper")
    assert (cfg.pretrain_steps, cfg.rl_steps, cfg.batch_size, cfg.lr_actor) == (40_000, 50_000, 128, 1e-5)
    assert make_config("bcq", "paper").rl_steps == 90_000 and not make_config("bcq").net.alix
    assert make_config("cql", "paper").pretrain_steps == 40_000
    assert not make_config("casog-no-per").per and not make_config("casog-no-alix").net.alix
    cfg = make_config("casog", "cpu", {"net.downsample": "4", "per": "false", "gamma": "0.95"})
    assert cfg.net.downsample == 4 and cfg.per is False and cfg.gamma == 0.95
    with pytest.raises(ValueError, match="unknown"):
        make_config("casog", "smoke", {"discount": "0.9"})


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    from casog.data.dataset import write_dataset
    from casog.demos.generate import volunteer_episodes
    from casog.demos.volunteers import VOLUNTEERS
    from casog.sim.phantom import Phantom

    root = tmp_path_factory.mktemp("ds")
    ph = Phantom.default()
    write_dataset(root, volunteer_episodes(0, ph, volunteers=VOLUNTEERS[:1], deliveries=2), [ph])
    return root


def test_cli_train_resume_and_td(dataset_dir, tmp_path):
    from casog.cli import app

    runner = CliRunner()
    out = tmp_path / "run"
    args = ["train", "--algo", "casog", "--data", str(dataset_dir), "--preset", "smoke", "--seed", "1",
            "--out", str(out), "--set", "rl_steps=4", "--quiet"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert json.loads((out / "config.json").read_text())["seed"] == 1
    res = runner.invoke(app, [*args, "--resume"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["td", "--model", str(out), "--data", str(dataset_dir), "--out", str(tmp_path / "td.npz")])
    assert res.exit_code == 0, res.output
    z = np.load(tmp_path / "td.npz")
    assert z["td"].shape == z["episode"].shape and z["tip"].shape == (len(z["td"]), 2)
    res = runner.invoke(app, ["train", "--algo", "nope", "--data", str(dataset_dir), "--out", str(out)])
    assert res.exit_code != 0
    assert runner.invoke(app, ["train", "--help"]).exit_code == 0


@pytest.mark.slow
@pytest.mark.parametrize("alix", [False, True])
def test_compiled_update_gives_the_same_losses(toy, alix):
    """torch.compile around the loss computation (opt-in) must not change the numbers (~40 s to compile),
    A-LIX's kernel included (its random shift drawn as eager draws it: inductor's ``fallback_random``)."""
    from torch._inductor import config as inductor_config

    from casog.algos import loss_dict

    torch._dynamo.reset()
    results = []
    for compiled in (False, True):
        torch.manual_seed(0)
        cfg = make_config("casog", "smoke", compile=compiled, **{"net.alix": alix})
        algo = build_algorithm(cfg, CPU)
        data = DeviceData(toy, CPU, algo.net.cfg)
        out = []
        with inductor_config.patch(fallback_random=True):
            for i, phase in enumerate(("pretrain", "rl", "rl")):
                torch.manual_seed(i)
                loss, _ = algo.update(data.batch(torch.randint(len(data), (16,))), phase)
                out.append({k: v.item() for k, v in loss_dict(loss).items()})
        results.append(out)
    for eager, comp in zip(*results, strict=True):
        assert eager.keys() == comp.keys()
        for k in eager:
            assert comp[k] == pytest.approx(eager[k], rel=1e-3, abs=1e-4), k


@pytest.mark.parametrize("mode", ["summed", "separate", "imitation"])
def test_pretraining_steps_the_encoder_once_on_the_summed_gradient(toy, mode):
    """Adam's first step moves a parameter by lr·g/(|g| + ε) = lr·sign(g) (bias-corrected m/√v), so after
    one pretraining step from the same start: "summed" moves the encoder by lr_encoder·sign(∇J_im +
    ∇J(Q)) — one step; "separate" by lr_encoder·(sign ∇J_im + sign ∇J(Q)) — two; "imitation" by
    lr_encoder·sign(∇J_im) (J(Q) has no gradient there). The policy head moves by
    lr_imitation·sign(∇J_im), the Q head by lr_critic·sign(∇J(Q))."""
    cfg = make_config("casog", "smoke", pretrain_encoder=mode, lr_encoder=1e-3, lr_imitation=3e-3,
                      lr_actor=7e-5, lr_critic=2e-3, precision="fp32", **{"net.alix": False})
    torch.manual_seed(0)
    algo = build_algorithm(cfg, CPU)
    algo.train_mode()
    b = DeviceData(toy, CPU, algo.net.cfg).batch(torch.arange(16))
    named = dict(algo.net.named_parameters())
    loss, total, _ = algo.compute(b, "pretrain")
    grads = lambda j: [torch.zeros_like(p) if g is None else g for p, g in zip(  # noqa: E731
        named.values(), torch.autograd.grad(j, list(named.values()), retain_graph=True, allow_unused=True), strict=True)]
    g_im, g_q = dict(zip(named, grads(loss.imitation), strict=True)), dict(zip(named, grads(total), strict=True))
    before = {k: p.detach().clone() for k, p in named.items()}
    algo.update(b, "pretrain")
    step = lambda lr, g: -lr * g / (g.abs() + 1e-8)  # noqa: E731 - Adam's first step
    if mode == "imitation":
        assert all(not g_q[k].any() for k in named if k.startswith("encoder."))
        assert any(g_q[k].any() for k in named if k.startswith("q."))
    for k, p in named.items():
        if k.startswith("encoder."):
            want = (step(cfg.lr_encoder, g_im[k] + g_q[k]) if mode in ("summed", "imitation")
                    else step(cfg.lr_encoder, g_im[k]) + step(cfg.lr_encoder, g_q[k]))
        elif k.startswith("policy."):
            want = step(cfg.lr_imitation, g_im[k])
        else:
            want = step(cfg.lr_critic, g_q[k])
        torch.testing.assert_close(p.detach() - before[k], want, atol=1e-5, rtol=1e-2)  # a sign error: 2e-3


def test_frozen_rl_encoder_keeps_the_pretrained_encoder_and_trains_both_heads(toy):
    """rl_encoder="frozen": an offline-RL step leaves the encoder (and its Q̄ copy's source) as it was;
    the Q head and the policy head still move. "critic" (the paper) moves the encoder."""
    for mode, encoder_moves in (("frozen", False), ("critic", True)):
        cfg = make_config("casog", "smoke", rl_encoder=mode, precision="fp32")
        algo, b = _batch(cfg, toy)
        algo.train_mode()
        before = {k: p.detach().clone() for k, p in algo.net.named_parameters()}
        algo.update(b, "rl")
        moved = {k: not torch.equal(p.detach(), before[k]) for k, p in algo.net.named_parameters()}
        assert any(v for k, v in moved.items() if k.startswith("encoder.convs")) is encoder_moves
        assert any(v for k, v in moved.items() if k.startswith("q."))
        assert any(v for k, v in moved.items() if k.startswith("policy."))
        if mode == "frozen":  # no backward reached the last A-LIX layer, so no J(S) step from a stale ND
            assert algo.net.alix.nd is None and algo.net.alix.shift_range.item() == pytest.approx(1.25)


def test_alix_pretrain_off_makes_the_layers_identities_in_pretraining_only(toy):
    """alix_pretrain=False: in pretraining the features are those of eval mode (no shift); in
    offline RL the layers shift again (training mode)."""
    cfg = make_config("casog", "smoke", alix_pretrain=False, precision="fp32")
    algo, b = _batch(cfg, toy)
    algo.train_mode()
    algo.update(b, "pretrain")
    assert not algo.net.alix.training
    pa = torch.cat([b.prev_action, b.action])
    with torch.no_grad():
        torch.testing.assert_close(algo.net.features(b.obs, pa), algo.net.eval().features(b.obs, pa))
    algo.update(b, "rl")
    assert algo.net.alix.training


def test_actor_imitation_adds_lambda_times_the_nll_of_the_data_action(toy):
    """actor_imitation = λ: J(π) = E[−αH − V^π] + λ·E[−log π(a|o)], the NLL from the same logits."""
    cfg0 = make_config("casog", "smoke", precision="fp32", **{"net.alix": False})
    algo, b = _batch(cfg0, toy)
    algo.train_mode()
    loss0, _, _ = algo.compute(b, "rl")
    algo.cfg = dataclasses.replace(cfg0, actor_imitation=0.7)
    loss1, _, _ = algo.compute(b, "rl")
    n = len(b)
    logits = algo.net.policy_logits(algo.net.features(b.obs, torch.cat([b.prev_action, b.action]))[:n])
    nll = -torch.log_softmax(logits, -1).gather(1, b.action[:, None]).mean()
    assert loss0.imitation is None
    torch.testing.assert_close(loss1.imitation, nll)
    torch.testing.assert_close(loss1.actor, loss0.actor + 0.7 * nll)


def test_imitation_learning_rate_drives_bc_and_bcq_policy_heads_only():
    cfg = make_config("casog", "smoke", lr_imitation=3e-3, lr_actor=7e-5)
    for algo_name, main_actor_lr in (("casog", 7e-5), ("cql", 7e-5), ("bc", 3e-3), ("bcq", 3e-3)):
        algo = build_algorithm(make_config(algo_name, "smoke", lr_imitation=3e-3, lr_actor=7e-5), CPU)
        lrs = {g["name"]: g["lr"] for g in algo.optimizer.param_groups}
        assert lrs["actor"] == main_actor_lr, algo_name
        if algo.uses_pretraining:
            assert {g["name"]: g["lr"] for g in algo.imitation_optimizer.param_groups} == {"actor": 3e-3}
    assert cfg.lr_imitation == 3e-3


def test_cli_trains_from_a_run_spec_and_evaluates_to_the_report_schema(dataset_dir, tmp_path):
    """One run spec: the config saved as JSON is the config `casog train --spec` runs (config.json); `casog
    eval --json` writes an EvalReport."""
    from casog.cli import app
    from casog.evaluate import EvalReport
    from casog.train import TrainConfig

    runner = CliRunner()
    spec = make_config("bc", "smoke", {"pretrain_steps": 4, "net.hidden": 32}, seed=3)
    spec.save(tmp_path / "run.json")
    out = tmp_path / "run"
    res = runner.invoke(app, ["train", "--spec", str(tmp_path / "run.json"), "--data", str(dataset_dir),
                              "--out", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    ran = TrainConfig.load(out / "config.json")
    resolved = dataclasses.replace(ran.net, image_shape=spec.net.image_shape, bf16=False, channels_last=False)
    assert dataclasses.replace(ran, net=resolved) == spec  # image shape and precision resolved, nothing else
    assert TrainConfig.load(tmp_path / "run.json") == spec
    res = runner.invoke(app, ["train", "--spec", str(tmp_path / "run.json"), "--algo", "casog",
                              "--data", str(dataset_dir), "--out", str(out)])
    assert res.exit_code != 0 and "--set" in res.output  # the spec holds the whole config

    res = runner.invoke(app, ["eval", str(out), "--n", "2", "--seeds", "0,1", "--device", "auto",
                              "--json", str(tmp_path / "eval.json")])
    assert res.exit_code == 0, res.output
    report = EvalReport.from_dict(json.loads((tmp_path / "eval.json").read_text()))
    assert report.n_episodes == 4 and report.seeds == [0, 1] and len(report.per_seed[1].deliveries) == 2
    assert report.selection == "greedy"
    for args, selection in ((["--selection", "controls"], "controls"), (["--sample"], "sampled")):
        res = runner.invoke(app, ["eval", str(out), "--n", "1", "--seeds", "0", "--json", str(tmp_path / "e.json"),
                                  *args])
        assert res.exit_code == 0, res.output
        assert json.loads((tmp_path / "e.json").read_text())["selection"] == selection
    for args in (["--selection", "argmax"], ["--sample", "--selection", "controls"]):
        res = runner.invoke(app, ["eval", str(out), "--n", "1", "--seeds", "0", *args])
        assert res.exit_code != 0 and "selection" in res.output


def _moved_by_one_update(cfg, toy, phase):
    algo, b = _batch(cfg, toy)
    algo.train_mode()
    before = {k: p.detach().clone() for k, p in algo.net.named_parameters()}
    algo.update(b, phase)
    moved = {k: not torch.equal(p.detach(), before[k]) for k, p in algo.net.named_parameters()}
    return (any(v for k, v in moved.items() if k.startswith("encoder.convs")),
            any(v for k, v in moved.items() if k.startswith("q.")))


def test_cql_reads_the_encoder_switches(toy):
    """CQL's pretraining with pretrain_encoder="imitation": the CQL loss has no gradient in the
    encoder, the Q head has one, and J_im still trains the encoder; rl_encoder="frozen": an offline-RL
    step leaves the encoder as it was and moves the Q head. The paper's forms move it."""
    cfg = make_config("cql", "smoke", pretrain_encoder="imitation", precision="fp32")
    algo, b = _batch(cfg, toy)
    enc = list(algo.net.encoder.convs.parameters())
    loss, total, _ = algo.compute(b, "pretrain")
    g = torch.autograd.grad(total, enc + list(algo.net.q.parameters()), allow_unused=True, retain_graph=True)
    assert all(x is None or not x.any() for x in g[:len(enc)])
    assert any(x is not None and x.any() for x in g[len(enc):])
    assert all(x is not None and x.any() for x in torch.autograd.grad(loss.imitation, enc))
    for mode, encoder_moves in (("frozen", False), ("critic", True)):
        enc_moved, q_moved = _moved_by_one_update(make_config("cql", "smoke", rl_encoder=mode, precision="fp32"),
                                                  toy, "rl")
        assert enc_moved is encoder_moves and q_moved


def test_bcq_encoder_imitation_keeps_the_td_loss_out_of_the_encoder(toy):
    """bcq_encoder="imitation": the Huber TD loss reaches the Q head but not the encoder, G's loss
    reaches the encoder; "summed" (Fujimoto et al.'s shared network) lets both reach it."""
    for mode in ("imitation", "summed"):
        cfg = make_config("bcq", "smoke", bcq_encoder=mode, precision="fp32")
        algo, b = _batch(cfg, toy)
        enc = list(algo.net.encoder.convs.parameters())
        loss, _, _ = algo.compute(b, "rl")
        g_td = torch.autograd.grad(loss.critic, enc + list(algo.net.q.parameters()), allow_unused=True,
                                   retain_graph=True)
        assert any(x is not None and x.any() for x in g_td[:len(enc)]) is (mode == "summed")
        assert any(x is not None and x.any() for x in g_td[len(enc):])
        assert all(x is not None and x.any() for x in torch.autograd.grad(loss.imitation, enc))
    with pytest.raises(ValueError, match="bcq_encoder"):
        make_config("bcq", "smoke", bcq_encoder="frozen")


def test_cql_takes_casogs_encoder_rule_from_the_preset():
    """CQL's pretraining is CASOG's, encoder rule included: the paper's form at the paper preset, the
    cpu preset's departures there (chosen on seed 100); an override still wins. BCQ keeps Fujimoto
    et al.'s shared network at the paper preset and learns its encoder from G alone at cpu."""
    assert (make_config("cql", "paper").pretrain_encoder, make_config("cql", "paper").rl_encoder) == ("summed", "critic")
    cfg, casog = make_config("cql", "cpu"), make_config("casog", "cpu")
    assert (cfg.pretrain_encoder, cfg.rl_encoder) == (casog.pretrain_encoder, casog.rl_encoder) == ("imitation", "frozen")
    assert make_config("cql", "cpu", rl_encoder="critic").rl_encoder == "critic"
    assert (make_config("bcq", "paper").bcq_encoder, make_config("bcq", "cpu").bcq_encoder) == ("summed", "imitation")


def _twin_algos(cfg):
    torch.manual_seed(0)
    a = build_algorithm(cfg, CPU)
    torch.manual_seed(0)
    return a, build_algorithm(cfg, CPU)


@pytest.mark.parametrize("algo_name", ["casog", "cql"])
def test_a_feature_table_batch_gives_the_update_of_the_images(algo_name, toy):
    """With the encoder frozen and no A-LIX, one offline-RL update on cached features (FeatureTable)
    gives the losses and parameters of the same update on the images, once Q̄'s encoder is the
    encoder: the table holds o_t with a_{t−1} and o_{t+1} with a_t, row for row."""
    cfg = make_config(algo_name, "smoke", rl_encoder="frozen", precision="fp32", **{"net.alix": False})
    images, cached = _twin_algos(cfg)
    assert cached.caches_rl_features
    data = DeviceData(toy, CPU, images.net.cfg)
    for a in (images, cached):
        a.train_mode()
        a.freeze_target_encoder()
    table = FeatureTable(data, cached.net, batch_size=64)
    torch.manual_seed(1)
    idx = torch.randint(len(data), (16,))
    la, _ = images.update(data.batch(idx), "rl")
    lb, _ = cached.update(table.batch(idx), "rl")
    for k, v in loss_dict(la).items():
        torch.testing.assert_close(loss_dict(lb)[k], v, rtol=1e-5, atol=1e-6, msg=k)
    for (k, p), q in zip(images.state_tensors().items(), cached.state_tensors().values(), strict=True):
        torch.testing.assert_close(q, p, rtol=1e-5, atol=1e-6, msg=k)
    torch.testing.assert_close(cached.td_error(table.batch(idx)), images.td_error(data.batch(idx)),
                               rtol=1e-5, atol=1e-5)


def test_only_a_frozen_encoder_without_alix_caches_its_features():
    frozen = {"rl_encoder": "frozen", "net.alix": False}
    assert build_algorithm(make_config("casog", "smoke", frozen), CPU).caches_rl_features
    assert not build_algorithm(make_config("casog", "smoke", {**frozen, "rl_feature_cache": False}), CPU).caches_rl_features
    assert not build_algorithm(make_config("casog", "smoke", {**frozen, "net.alix": True}), CPU).caches_rl_features
    assert not build_algorithm(make_config("casog", "smoke", {**frozen, "rl_encoder": "critic"}), CPU).caches_rl_features
    assert not build_algorithm(make_config("bcq", "smoke", frozen), CPU).caches_rl_features  # BCQ trains its encoder


def test_the_cached_offline_rl_loop_trains_like_the_per_step_one(toy, tmp_path):
    """The trainer's FeatureTable path against the encoder run at every step. With target_ema = 1 Q̄'s
    encoder already is the encoder at the phase change, so the two runs compute the same thing."""
    base = {"rl_encoder": "frozen", "net.alix": False, "precision": "fp32", "target_ema": 1.0,
            "pretrain_steps": 4, "rl_steps": 8, "eval_every": 4, "valid_fraction": 0.25}
    for cache in (True, False):
        train(make_config("casog", "smoke", {**base, "rl_feature_cache": cache}), toy, tmp_path / str(cache), progress=False)
    a = load_file(str(tmp_path / "True" / "checkpoint" / "state.safetensors"))
    b = load_file(str(tmp_path / "False" / "checkpoint" / "state.safetensors"))
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5, msg=k)
    lines = [[json.loads(x) for x in (tmp_path / str(c) / "metrics.jsonl").read_text().splitlines()] for c in (True, False)]
    assert [x["step"] for x in lines[0]] == [x["step"] for x in lines[1]]
    evals = [x for x in lines[0] if x["kind"] == "eval" and x["phase"] == "rl"]
    assert evals and all("td_valid" in x for x in evals)
    for x, y in zip(*lines, strict=True):
        for k, v in x.items():
            if isinstance(v, float):
                assert v == pytest.approx(y[k], rel=1e-4, abs=1e-5), (x["step"], k)


def test_the_cached_loop_sets_target_encoder_to_the_frozen_encoder(toy, tmp_path):
    cfg = make_config("casog", "smoke", {"rl_encoder": "frozen", "net.alix": False, "pretrain_steps": 4, "rl_steps": 2})
    train(cfg, toy, tmp_path, progress=False)
    s = load_file(str(tmp_path / "checkpoint" / "state.safetensors"))
    enc = [k[4:] for k in s if k.startswith("net.encoder.")]
    assert enc and all(torch.equal(s[f"target.{k}"], s[f"net.{k}"]) for k in enc)
    assert not all(torch.equal(s[f"target.{k}"], s[f"net.{k}"]) for k in (k[4:] for k in s if k.startswith("net.q.")))


@pytest.mark.parametrize("algo_name", ["casog", "cql"])
def test_imitation_pretraining_without_a_shift_skips_the_next_rows_backward_and_changes_nothing(algo_name, toy):
    """pretrain_encoder="imitation" without a shifting A-LIX encodes o_t with autograd and o_{t+1}
    without (Algorithm.encode); with a shifting A-LIX both share one forward. With S = 0 the shift is
    the identity, so the two paths must give the same losses and the same update."""
    kw = {"net.alix": True, "net.shift_init": 0.0, "pretrain_encoder": "imitation", "precision": "fp32"}
    one = make_config(algo_name, "smoke", {**kw, "alix_pretrain": True})
    split = make_config(algo_name, "smoke", {**kw, "alix_pretrain": False})
    if algo_name == "cql":  # the baselines have no A-LIX of their own: switch its layers by hand
        one, split = (dataclasses.replace(c, net=dataclasses.replace(c.net, alix=True)) for c in (one, split))
    a, b = _twin_algos(one)[0], _twin_algos(split)[0]
    data = DeviceData(toy, CPU, a.net.cfg)
    batch = data.batch(torch.arange(16))
    for algo, shifting in ((a, True), (b, False)):
        algo.train_mode()
        algo.net.alix.train(shifting)
    with torch.no_grad():
        fa, fb = a.encode(batch, True), b.encode(batch, True)
    torch.testing.assert_close(fa[0], fb[0])
    la, _ = a.update(batch, "pretrain")
    lb, _ = b.update(batch, "pretrain")
    for k, v in loss_dict(lb).items():
        torch.testing.assert_close(v, loss_dict(la)[k], rtol=1e-5, atol=1e-6, msg=k)
    for (k, p), q in zip(a.net.named_parameters(), b.net.parameters(), strict=True):
        torch.testing.assert_close(q, p, rtol=1e-5, atol=1e-6, msg=k)


def test_pretrain_critic_after_orders_the_phases_and_keeps_the_imitation_budget():
    cfg = make_config("casog", "cpu", {"pretrain_critic": "after"})
    p, r = cfg.pretrain_steps, cfg.rl_steps
    assert (cfg.critic_steps, cfg.total_steps) == (p, 2 * p + r)
    assert [cfg.phase(s) for s in (0, p - 1, p, 2 * p - 1, 2 * p, 2 * p + r - 1)] == \
        ["pretrain", "pretrain", "critic", "critic", "rl", "rl"]
    assert make_config("casog", "cpu", {"pretrain_critic": "joint"}).critic_steps == 0
    # the baselines' budgets are the preset's imitation + offline-RL steps, not the critic's extra ones
    for algo in ("bc", "bcq", "casog-no-pretrain"):
        c = make_config(algo, "cpu", {"pretrain_critic": "after"})
        assert (c.critic_steps, c.total_steps) == (0, p + r), algo
    # where J(Q) trains the encoder the critic can only learn jointly: "after" is not read
    for kw in ({}, {"pretrain_encoder": "imitation"}, {"rl_encoder": "frozen"}):
        c = make_config("casog", "paper", {"pretrain_critic": "after", **kw})
        assert (c.critic_steps, c.phase(c.pretrain_steps)) == (0, "rl"), kw
    assert make_config("cql", "cpu").critic_steps == p  # CQL's pretraining is CASOG's
    # pretrain_critic_steps sets the critic's count (14k imitation, 6k J(Q), 2k RL: 22k steps)
    c = make_config("casog", "cpu", {"pretrain_steps": 14_000, "pretrain_critic_steps": 6_000})
    assert (c.critic_steps, c.total_steps) == (6_000, 22_000)
    assert [c.phase(s) for s in (13_999, 14_000, 19_999, 20_000)] == ["pretrain", "critic", "critic", "rl"]
    assert make_config("bc", "cpu", {"pretrain_critic_steps": 6_000}).total_steps == p + r
    with pytest.raises(ValueError, match="pretrain_critic_steps"):
        make_config("casog", "cpu", {"pretrain_critic_steps": -1})


@pytest.mark.parametrize("algo_name", ["casog", "cql"])
def test_pretrain_critic_after_is_not_read_where_the_critic_trains_the_encoder(algo_name, toy):
    """With J(Q) in the encoder (pretrain_encoder="summed") "after" cannot reorder anything: the
    pretraining step stays the joint one and still trains the Q head."""
    cfg = make_config(algo_name, "smoke", {"pretrain_critic": "after", "net.alix": False})
    algo, batch = _batch(cfg, toy)
    before = [p.detach().clone() for p in algo.net.q.parameters()]
    loss, _ = algo.update(batch, "pretrain")
    assert "critic" in loss_dict(loss)
    assert not all(torch.equal(a, b) for a, b in zip(before, algo.net.q.parameters(), strict=True))


@pytest.mark.parametrize("algo_name", ["casog", "cql"])
def test_pretrain_critic_after_reaches_the_same_encoder_and_policy_and_trains_the_critic_on_them(algo_name, toy, tmp_path):
    """With pretrain_encoder="imitation", J(Q) reaches neither the encoder nor π, so running the
    critic's pretraining steps after imitation must leave the imitation track as it was: the same
    encoder and π at the end of pretraining. The critic steps then move the Q head alone, with the
    transition weights still frozen."""
    base = {"rl_encoder": "frozen", "pretrain_encoder": "imitation", "net.alix": False, "precision": "fp32",
            "pretrain_steps": 6, "rl_steps": 2, "log_every": 2, "eval_every": 6, "checkpoint_every": 6}
    states = {}
    for mode in ("joint", "after"):
        cfg = make_config(algo_name, "smoke", {**base, "pretrain_critic": mode})
        train(cfg, toy, tmp_path / mode, progress=False, stop_at=6)
        states[mode, 6] = load_file(str(tmp_path / mode / "checkpoint" / "state.safetensors"))
    train(make_config(algo_name, "smoke", {**base, "pretrain_critic": "after"}), toy, tmp_path / "after",
          progress=False, resume=True, stop_at=12)
    states["after", 12] = load_file(str(tmp_path / "after" / "checkpoint" / "state.safetensors"))
    joint, imitated, critic = states["joint", 6], states["after", 6], states["after", 12]
    kept = [k for k in joint if k.startswith(("net.encoder.", "net.policy."))]
    q = [k for k in joint if k.startswith("net.q.")]
    assert kept and q
    for k in kept:
        torch.testing.assert_close(imitated[k], joint[k], rtol=1e-5, atol=1e-6, msg=k)
        assert torch.equal(critic[k], imitated[k]), k  # the critic steps leave encoder and π alone
    assert not any(torch.equal(joint[k], imitated[k]) for k in q)  # joint trained Q, "after" did not yet
    torch.manual_seed(0)  # the smoke config's seed: the network as the trainer initialised it
    init = build_algorithm(make_config(algo_name, "smoke", {**base, "pretrain_critic": "after"}), CPU).net.state_dict()
    assert all(torch.equal(imitated[k], init[k[4:]]) for k in q)  # imitation alone left Q untouched
    assert not all(torch.equal(critic[k], imitated[k]) for k in q)  # ... and now has
    assert torch.equal(critic["sampler.weights"], imitated["sampler.weights"])
    enc = [k[4:] for k in critic if k.startswith("net.encoder.")]
    assert all(torch.equal(critic[f"target.{k}"], critic[f"net.{k}"]) for k in enc)  # Q̄ reads the same features
    lines = [json.loads(x) for x in (tmp_path / "after" / "metrics.jsonl").read_text().splitlines()]
    phases = [x["phase"] for x in lines if x["kind"] == "train"]
    assert phases == ["pretrain"] * 3 + ["critic"] * 3
    assert "imitation" in lines[0] and "critic" not in lines[0]
    assert "critic" in [x for x in lines if x["phase"] == "critic"][0]


def test_a_channels_last_bf16_batch_holds_the_float32_batchs_images(toy):
    """DeviceData unpacks straight into NHWC for channels_last; the pixels are the NCHW unpacking's."""
    idx = torch.tensor([0, 5, 3, len(toy) - 1])
    plain = DeviceData(toy, CPU, NetConfig(image_shape=tuple(toy.image_shape)))
    fast = DeviceData(toy, CPU, NetConfig(image_shape=tuple(toy.image_shape), bf16=True, channels_last=True))
    a, b = plain.batch(idx).obs, fast.batch(idx).obs
    assert a.dtype == torch.float32 and a.is_contiguous()
    assert b.dtype == torch.bfloat16 and b.is_contiguous(memory_format=torch.channels_last)
    assert a.shape == b.shape == (8, 4, *toy.image_shape) and a.sum() > 0
    assert torch.equal(a, b.float())
