"""Each equation on hand-made tensors: V^π, the TD target, J(Q) and its pessimism signs, J(π), J(α),
J_im, the transition weights, CQL's logsumexp term, BCQ's filter."""

import math

import pytest
import torch

from casog.algos import losses as L
from casog.train.per import TransitionSampler

torch.set_num_threads(1)


def test_v_pi_mixes_target_and_online_values():
    pi = torch.tensor([[0.5, 0.5, 0.0]])
    q_bar = torch.tensor([[2.0, 4.0, 100.0]])  # π^T Q̄ = 3
    q = torch.tensor([[10.0, 0.0, -100.0]])  # π^T Q = 5
    assert L.v_pi(pi, q_bar, q, w=0.5).item() == pytest.approx(4.0)
    assert L.v_pi(pi, q_bar, q, w=1.0).item() == pytest.approx(3.0)
    assert L.v_pi(pi, q_bar, q, w=0.0).item() == pytest.approx(5.0)


def test_td_target_does_not_bootstrap_terminal_states():
    y = L.td_target(torch.tensor([1.0, 1.0]), torch.tensor([False, True]), 0.9, torch.tensor([10.0, 10.0]))
    assert y.tolist() == pytest.approx([10.0, 1.0])


def test_gather_actions_any_leading_dims():
    q = torch.arange(2 * 3 * 4, dtype=torch.float32).reshape(2, 3, 4)
    out = L.gather_actions(q, torch.tensor([0, 3, 1]))
    assert out.tolist() == [[0, 7, 9], [12, 19, 21]]
    assert L.gather_actions(q[0], torch.tensor([2, 2, 2])).tolist() == [2, 6, 10]


def test_critic_loss_on_hand_values():
    q_data = torch.tensor([[1.0, 2.0], [0.0, 3.0]])  # (E=2, B=2)
    y = torch.tensor([2.0, 2.0])
    v_o = torch.tensor([1.0, 1.0])
    j, bell, pess = L.critic_loss(q_data, y, v_o, beta=2.5)
    # Bellman: row 0: (2−1)² + (2−0)² = 5; row 1: 0 + 1 = 1 → mean 3
    assert bell.item() == pytest.approx(3.0)
    # Q = min: (0, 2); conservative E[V − Q] = ((1−0) + (1−2)) / 2 = 0
    assert pess.item() == pytest.approx(0.0)
    assert j.item() == pytest.approx(7.5)


def test_critic_loss_atac_relative_term_on_each_critic():
    # Two critics, one state, three actions; the data took action 0; π = (0.5, 0.5, 0).
    q = torch.tensor([[[1.0, 3.0, 9.0]], [[2.0, 0.0, -9.0]]], requires_grad=True)  # (E=2, B=1, A=3)
    pi = torch.tensor([[0.5, 0.5, 0.0]])
    q_data = L.gather_actions(q, torch.tensor([0]))  # (2, 1): 1, 2
    v_o = L.expected_q(pi, q)  # (2, 1): 2, 1
    y = torch.tensor([2.0])
    j, bell, pess = L.critic_loss(q_data, y, v_o, beta=2.5)
    # Σ_i E[π^T Q_i − Q_i(a)] = (2 − 1) + (1 − 2) = 0; Bellman (2−1)² + (2−2)² = 1
    assert (bell.item(), pess.item(), j.item()) == pytest.approx((1.0, 0.0, 2.5))
    L.pessimism(q_data, v_o).backward()
    # each critic: ∂/∂Q_i(a_data) = π(a_data) − 1 = −0.5 (pushed up), ∂/∂Q_i(a_1) = +0.5 (pushed down)
    # with equal weight — not the half-relative 1 vs 0.5 of a V^π that mixes in Q̄.
    assert q.grad[:, 0].tolist() == [[-0.5, 0.5, 0.0], [-0.5, 0.5, 0.0]]


def test_mixed_pessimism_is_half_relative():
    # The paper's V^π(o) = w·π^TQ̄ + (1 − w)·π^TQ: Q̄ carries no gradient, so at π = the data action
    # the term still lifts Q(o, a_data) by w (the reason "online" is the default).
    q = torch.tensor([[1.0, 5.0]], requires_grad=True)
    pi = torch.tensor([[1.0, 0.0]])
    q_data = L.gather_actions(q, torch.tensor([0]))
    v = L.v_pi(pi, torch.tensor([[1.0, 5.0]]), q, w=0.5)
    L.pessimism(q_data, v).backward()
    assert q.grad.tolist() == [[-0.5, 0.0]]


def test_logsumexp_pessimism_pushes_down_actions_the_policy_never_takes():
    # π = the data action (0): ATAC's relative term leaves the unseen actions alone (π weight 0);
    # CQL(H)'s soft maximum pushes each down by its softmax weight in Q, here 1/3 at equal values.
    q = torch.zeros(1, 1, 3, requires_grad=True)  # (E=1, B=1, A=3)
    q_data = L.gather_actions(q, torch.tensor([0]))
    pi = torch.tensor([[1.0, 0.0, 0.0]])
    L.pessimism(q_data, L.expected_q(pi, q)).backward()
    assert q.grad[0, 0].tolist() == [0.0, 0.0, 0.0]
    q.grad = None
    lse = torch.logsumexp(q, -1)
    assert lse.item() == pytest.approx(math.log(3))
    L.pessimism(L.gather_actions(q, torch.tensor([0])), lse).backward()
    assert q.grad[0, 0].tolist() == pytest.approx([1 / 3 - 1, 1 / 3, 1 / 3])


def test_double_q_target_online_chooses_target_values():
    online = torch.tensor([[[0.0, 5.0, 1.0]], [[0.0, 1.0, 3.0]]])  # mean (0, 3, 2): a* = 1
    target = torch.tensor([[[9.0, 4.0, 9.0]], [[9.0, 2.0, 9.0]]])  # min at a* = 2 (max would be 9)
    y = L.double_q_target(torch.tensor([1.0]), torch.tensor([False]), 0.9, online, target)
    assert y.item() == pytest.approx(1.0 + 0.9 * 2.0)
    assert L.double_q_target(torch.tensor([1.0]), torch.tensor([True]), 0.9, online, target).item() == 1.0


def test_pessimism_signs_push_unseen_actions_opposite_ways():
    # One state, two actions: the data took action 0; π prefers the unseen action 1.
    pi = torch.tensor([[0.2, 0.8]])
    for sign, unseen_direction in (("conservative", -1), ("printed", +1)):
        q = torch.tensor([[1.0, 1.0]], requires_grad=True)
        v = L.expected_q(pi, q)
        L.pessimism(L.gather_actions(q, torch.tensor([0])), v, sign).backward()
        # gradient descent moves Q by −grad: conservative lowers the unseen action's value.
        assert math.copysign(1, -q.grad[0, 1].item()) == unseen_direction
        assert math.copysign(1, -q.grad[0, 0].item()) == -unseen_direction
    q = torch.tensor([3.0]), torch.tensor([1.0])
    assert L.pessimism(*q, "conservative").item() == -2.0 and L.pessimism(*q, "printed").item() == 2.0
    with pytest.raises(ValueError):
        L.pessimism(*q, "optimistic")


def test_entropy_and_imitation():
    assert L.entropy(torch.zeros(3, 10)).tolist() == pytest.approx([math.log(10)] * 3)
    logits = torch.log(torch.tensor([[0.5, 0.25, 0.25]]))
    assert L.imitation_loss(logits, torch.tensor([1])).item() == pytest.approx(math.log(4))


def test_actor_loss_rewards_entropy_and_value():
    # Equal values: only the entropy term acts, and descent must make π *more* uniform.
    logits = torch.tensor([[2.0, 0.0, 0.0]], requires_grad=True)
    q = torch.ones(1, 3)
    for _ in range(20):
        probs = logits.softmax(-1)
        j = L.actor_loss(L.entropy(logits), L.expected_q(probs, q), torch.tensor(1.0))
        g, = torch.autograd.grad(j, logits)
        logits = (logits - 0.5 * g).detach().requires_grad_()
    assert L.entropy(logits).item() > L.entropy(torch.tensor([[2.0, 0.0, 0.0]])).item()
    # α = 0: pure value maximisation, π moves to the best action.
    logits = torch.zeros(1, 3, requires_grad=True)
    j = L.actor_loss(L.entropy(logits), L.expected_q(logits.softmax(-1), torch.tensor([[0.0, 5.0, 0.0]])),
                     torch.tensor(0.0))
    j.backward()
    assert logits.grad.argmin().item() == 1


@pytest.mark.parametrize("h,direction", [(2.0, -1), (0.5, +1)])
def test_alpha_falls_when_entropy_above_target(h, direction):
    log_alpha = torch.zeros((), requires_grad=True)
    L.alpha_loss(log_alpha.exp(), torch.tensor([h]), 1.0).backward()
    assert math.copysign(1, -log_alpha.grad.item()) == direction
    # ∂J(α)/∂log α = α·(H − H̄), here α = 1
    assert log_alpha.grad.item() == pytest.approx(h - 1.0)


def test_alpha_learning_rate_lets_alpha_move_within_the_cpu_budget():
    """Adam moves log α by at most about lr per step: while H stays above H̄, the paper's 2e-4 leaves α
    above 0.25 after the cpu preset's RL steps, its lr_alpha takes it below 0.1."""
    from casog.train import make_config

    cfg = make_config("casog", "cpu")

    def alpha_after(lr: float) -> float:
        log_alpha = torch.zeros((), requires_grad=True)
        opt = torch.optim.Adam([log_alpha], lr=lr)
        for _ in range(cfg.rl_steps):
            opt.zero_grad()
            L.alpha_loss(log_alpha.exp(), torch.tensor([2.0]), cfg.target_entropy).backward()
            opt.step()
        return log_alpha.exp().item()

    assert alpha_after(2e-4) > 0.25
    assert alpha_after(cfg.lr_alpha) < 0.1


def test_shift_loss_value():
    assert L.shift_loss(torch.tensor(2.0), torch.tensor(0.635), 0.535).item() == pytest.approx(-0.2)


def test_transition_weight_ema_clipping_and_repeats():
    f = torch.tensor([20.0, 20.0, 20.0, 5.0, 7.0])
    idx = torch.tensor([0, 1, 1, 3, 4])
    td = torch.tensor([0.0, 2.0, 4.0, 100.0, 0.5])
    new = L.transition_weight_update(f, idx, td, tau=0.1, eps1=1.0, eps2=20.0)
    expected = [
        0.9 * 20 + 0.1 * 1.0,  # |δ| 0 → floor ε1
        0.9 * 20 + 0.1 * (3.0 + 1.0),  # drawn twice: once, with the mean |δ| = 3
        20.0,  # not sampled: unchanged
        0.9 * 5 + 0.1 * 20.0,  # clipped at ε2
        0.9 * 7 + 0.1 * 1.5,
    ]
    assert new.tolist() == pytest.approx(expected)
    # independent of the order of the rows
    perm = torch.tensor([4, 2, 0, 3, 1])
    assert torch.allclose(L.transition_weight_update(f, idx[perm], td[perm], 0.1, 1.0, 20.0), new)


def test_sample_probabilities_and_sampler_frequencies():
    f = torch.tensor([1.0, 3.0, 6.0])
    assert L.sample_probabilities(f, 1.0).tolist() == pytest.approx([0.1, 0.3, 0.6])
    assert L.sample_probabilities(f, 2.0).tolist() == pytest.approx([1 / 46, 9 / 46, 36 / 46])
    torch.manual_seed(0)
    s = TransitionSampler(3, torch.device("cpu"))
    assert torch.equal(s.weights, torch.full((3,), 20.0))  # initialised at ε2: uniform
    s.weights = f.clone()
    counts = torch.bincount(s.sample(20000), minlength=3).float() / 20000
    assert counts.tolist() == pytest.approx([0.1, 0.3, 0.6], abs=0.02)
    u = TransitionSampler(3, torch.device("cpu"), prioritised=False)
    u.update(torch.tensor([0]), torch.tensor([5.0]))
    assert torch.equal(u.weights, torch.full((3,), 20.0))


def test_cql_logsumexp_term():
    q = torch.tensor([[[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]]])  # (E=1, B=2, A=3)
    a = torch.tensor([0, 2])
    lse = math.log(math.exp(1) + math.exp(2) + math.exp(3))
    expected = ((lse - 1.0) + (math.log(3) - 0.0)) / 2
    assert L.cql_conservative_term(q, a).item() == pytest.approx(expected, rel=1e-6)
    assert L.cql_conservative_term(q.expand(2, 2, 3), a).item() == pytest.approx(2 * expected, rel=1e-6)


def test_bcq_filter_keeps_actions_above_threshold_of_the_best():
    p = torch.tensor([[0.50, 0.20, 0.14, 0.16]])
    mask = L.bcq_action_mask(p.log(), 0.3)  # keep p / 0.5 > 0.3, i.e. p > 0.15
    assert mask.tolist() == [[True, True, False, True]]
    q = torch.tensor([[0.0, 1.0, 9.0, 2.0]])
    assert L.masked_argmax(q, mask).item() == 3  # the best Q (action 2) is filtered out
    assert L.bcq_action_mask(torch.tensor([[5.0, -50.0]]), 0.99).tolist() == [[True, False]]


def test_huber():
    assert L.huber(torch.tensor([0.5, -3.0])).tolist() == pytest.approx([0.125, 2.5])
