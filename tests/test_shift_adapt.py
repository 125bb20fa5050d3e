"""Where J(S) adapts A-LIX's S (issue 30: the "with A-LIX" row never adapted it, because J(S) ran only
in offline RL, where that row's encoder is frozen). ``alix_adapt="rl"`` is the paper's rule (S frozen in
pretraining, adapted in offline RL from J(Q)'s gradient); ``"encoder"`` adapts S after every step whose
backward reaches the encoder, and leaves it where none does (a frozen encoder: nothing to adapt)."""

from __future__ import annotations

import pytest
import torch

from casog.algos import losses as L
from casog.train import make_config, train
from casog.train.data import DeviceData
from casog.train.toy import toy_transitions
from casog.train.trainer import build_algorithm

torch.set_num_threads(1)
CPU = torch.device("cpu")
CPU_SWITCHES = {"pretrain_encoder": "imitation", "rl_encoder": "frozen", "pretrain_critic": "after",
                "actor_imitation": 8.0, "net.alix": True}


@pytest.fixture(scope="module")
def toy():
    return toy_transitions(n_episodes=8, steps=20, seed=0)


def _algo_and_batch(cfg, toy):
    torch.manual_seed(0)
    algo = build_algorithm(cfg, CPU)
    data = DeviceData(toy, CPU, algo.net.cfg)
    return algo, data.batch(torch.randint(len(data), (16,)))


def test_encoder_rule_adapts_s_in_imitation_by_j_s(toy):
    """The cpu preset's imitation (J_im alone trains the encoder): one step moves S as one Adam step
    on J(S) = −S·(ND − ND̄) from the ND that J_im's backward measured — by lr_shift, against ND − ND̄."""
    cfg = make_config("casog", "cpu", CPU_SWITCHES, compile=False, alix_adapt="encoder")
    algo, b = _algo_and_batch(cfg, toy)
    alix = algo.net.alix
    s0 = alix.shift_range.item()
    loss, _ = algo.update(b, "pretrain")
    nd = loss.nd.item()
    # Adam's first step moves shift_param by lr against the sign of dJ/dS = −(ND − ND̄); S = S_max·param
    expected = s0 + cfg.net.shift_max * cfg.lr_shift * (1 if nd > cfg.nd_target else -1)
    assert loss.shift_loss.item() == pytest.approx(L.shift_loss(torch.tensor(s0), loss.nd, cfg.nd_target).item())
    assert alix.shift_range.item() == pytest.approx(expected, rel=1e-4)


def test_paper_rule_keeps_s_frozen_in_imitation(toy):
    cfg = make_config("casog", "cpu", CPU_SWITCHES, compile=False, alix_adapt="rl")  # the paper's rule
    algo, b = _algo_and_batch(cfg, toy)
    s0 = algo.net.alix.shift_range.item()
    loss, _ = algo.update(b, "pretrain")
    assert loss.nd is not None and loss.shift_loss is None and algo.net.alix.shift_range.item() == s0


@pytest.mark.parametrize("rule", ["rl", "encoder"])
def test_a_frozen_encoder_leaves_s_nothing_to_adapt(toy, rule):
    """Offline RL with rl_encoder="frozen": no gradient reaches the A-LIX layers, no ND, S unchanged
    whichever rule (the layers still shift the features: a fixed-shift augmentation there)."""
    cfg = make_config("casog", "cpu", CPU_SWITCHES, compile=False, alix_adapt=rule)
    algo, b = _algo_and_batch(cfg, toy)
    s0 = algo.net.alix.shift_range.item()
    for phase in ("critic", "rl"):
        loss, _ = algo.update(b, phase)
        assert loss.nd is None and loss.shift_loss is None
    assert algo.net.alix.shift_range.item() == s0


def test_the_with_alix_variant_of_the_cpu_preset_adapts_s_over_a_run(toy, tmp_path):
    """The row as it runs (cpu preset, --set net.alix=true): S moves during imitation and stays put
    after it (the frozen encoder); before the fix it never moved."""
    cfg = make_config("casog", "cpu", {"net.alix": True, "net.shift_init": 0.625, "net.shift_max": 1.25,
                                       "compile": False, "threads": 1, "pretrain_steps": 8, "rl_steps": 4,
                                       "pretrain_critic_steps": 4, "log_every": 2, "eval_every": 4,
                                       "checkpoint_every": 4, "batch_size": 16})
    assert cfg.alix_adapt == "encoder"
    r = train(cfg, toy, tmp_path, progress=False)
    shifts = {m["step"]: m["shift"] for m in r.metrics if m["kind"] == "eval"}  # S at that step
    assert [m["phase"] for m in r.metrics if m["kind"] == "eval"] == ["pretrain", "pretrain", "critic", "rl"]
    assert shifts[4] != 0.625 and shifts[8] != shifts[4]  # adapts in imitation
    assert shifts[16] == shifts[12] == shifts[8]  # frozen encoder afterwards: S where imitation left it


def test_the_paper_loop_adapts_s_in_offline_rl_only(toy):
    cfg = make_config("casog", "paper70", {"batch_size": 16, "threads": 1})
    assert (cfg.alix_adapt, cfg.rl_encoder, cfg.net.alix, cfg.net.shift_init) == ("rl", "critic", True, 0.625)
    algo, b = _algo_and_batch(cfg, toy)
    s0 = algo.net.alix.shift_range.item()
    algo.update(b, "pretrain")
    assert algo.net.alix.shift_range.item() == s0
    loss, _ = algo.update(b, "rl")
    assert loss.nd is not None and algo.net.alix.shift_range.item() != s0
