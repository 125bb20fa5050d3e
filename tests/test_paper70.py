"""The ``paper70`` preset (issue 30, B) is the paper's method and budget, differing from ``paper`` only
in what the 70×70 input forces (the max-pool, A-LIX's shift halved with it), the batch and how often
it checkpoints."""

from __future__ import annotations

import pytest

from casog.train import make_config


def _diff(a, b):
    da, db = a.to_dict(), b.to_dict()
    top = {k: (da[k], db[k]) for k in da if k != "net" and da[k] != db[k]}
    net = {f"net.{k}": (da["net"][k], db["net"][k]) for k in da["net"] if da["net"][k] != db["net"][k]}
    return top | net


@pytest.mark.parametrize("algo", ["casog", "bc", "bcq", "cql", "casog-no-per", "casog-no-alix", "casog-no-pretrain"])
def test_paper70_differs_from_paper_only_in_input_size_batch_and_checkpoints(algo):
    diff = _diff(make_config(algo, "paper"), make_config(algo, "paper70"))
    assert diff == {"batch_size": (128, 64), "checkpoint_every": (5000, 2000), "net.downsample": (1, 2),
                    "net.shift_init": (1.25, 0.625), "net.shift_max": (2.5, 1.25)}


def test_paper70_is_casog_as_printed():
    cfg = make_config("casog", "paper70")
    assert (cfg.pretrain_steps, cfg.rl_steps, cfg.batch_size, cfg.net.input_shape) == (40_000, 50_000, 64, (70, 70))
    assert (cfg.pretrain_encoder, cfg.rl_encoder, cfg.pretrain_critic) == ("summed", "critic", "joint")
    assert (cfg.lr_critic, cfg.lr_actor, cfg.lr_imitation, cfg.lr_encoder) == (2e-4, 1e-5, 1e-5, 2e-4)
    assert cfg.actor_imitation == 0 and cfg.per and cfg.net.alix and cfg.alix_pretrain and cfg.alix_adapt == "rl"
    assert (cfg.gamma, cfg.alpha_init, cfg.target_entropy, cfg.beta, cfg.w, cfg.target_ema, cfg.nd_target) == (
        0.9, 1.0, 1.0, 2.5, 0.5, 0.05, 0.535)
    # S starts at the same fraction of its range as the paper's 1.25 of 2.5 px
    assert cfg.net.shift_init / cfg.net.shift_max == 0.5
