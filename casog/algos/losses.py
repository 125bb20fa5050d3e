"""Pure loss functions of CASOG and the baselines, named after the paper's equations.

Every function takes plain tensors and returns tensors, so each can be pinned on hand-made values
(tests/test_losses.py). Shapes: B batch, A = 10 actions, E = ensemble size of the Q head (2).
The algorithms (casog/algos/*.py) only wire networks into these functions.

Sign conventions (docs/algorithms.md, "Signs"): every J(·) here is *minimised*.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

# ----------------------------------------------------------------------------------------------
# Values and targets
# ----------------------------------------------------------------------------------------------


def expected_q(probs: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """π(o)ᵀQ(o): (B, A), (B, A) → (B,)."""
    return (probs * q).sum(-1)


def v_pi(probs: torch.Tensor, q_target: torch.Tensor, q_online: torch.Tensor, w: float) -> torch.Tensor:
    """Eq. V: V^π(o) = w·π(o)ᵀQ̄(o) + (1 − w)·π(o)ᵀQ(o). All (B, A) → (B,).

    Q and Q̄ are the clipped (min over the ensemble) values of Eq. clipped Q. Which inputs carry
    gradient is the caller's choice: the critic loss lets Q's gradient through, J(π) only π's.
    """
    return w * expected_q(probs, q_target) + (1.0 - w) * expected_q(probs, q_online)


def td_target(reward: torch.Tensor, done: torch.Tensor, gamma: float, v_next: torch.Tensor) -> torch.Tensor:
    """y = r_t + γ·(1 − done)·V(o_{t+1}): a terminal o_{t+1} (success, torque, exit) has no future."""
    return reward + gamma * (1.0 - done.float()) * v_next


def gather_actions(q: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """Q(o, a) of the data actions: q (..., B, A), action (B,) → (..., B)."""
    idx = action.long().view(*([1] * (q.dim() - 2)), -1, 1).expand(*q.shape[:-1], 1)
    return q.gather(-1, idx).squeeze(-1)


# ----------------------------------------------------------------------------------------------
# CASOG: J(Q), J(π), J(α), J(S), J_im
# ----------------------------------------------------------------------------------------------

PESSIMISM_SIGNS = ("conservative", "printed")


def pessimism(q_data: torch.Tensor, v_o: torch.Tensor, sign: str = "conservative") -> torch.Tensor:
    """The second term of J(Q): (..., B), (..., B) → scalar, the mean over B summed over leading
    dims (critics).

    "conservative" (default): E[V(o) − Q(o, a)] — minimising it lowers Q under the policy and raises
    it at the data action, the pessimism ATAC's E[f(s, π) − f(s, a)] expresses. "printed": the
    paper's E[Q(o, a) − V^π(o)], whose minimisation raises the values of actions the data never took.
    """
    if sign == "conservative":
        return (v_o - q_data).mean(-1).sum()
    if sign == "printed":
        return (q_data - v_o).mean(-1).sum()
    raise ValueError(f"pessimism_sign must be one of {PESSIMISM_SIGNS}, not {sign!r}")


def bellman_loss(q_data: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """E[Σ_i (y − Q_i(o, a))²]: q_data (E, B) per critic, y (B,) → scalar (sum over critics)."""
    return (y.unsqueeze(0) - q_data).square().sum(0).mean()


def critic_loss(q_data: torch.Tensor, y: torch.Tensor, v_o: torch.Tensor, beta: float,
                sign: str = "conservative") -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Eq. J(Q) = β·E[Σ_i (r + γV^π(o') − Q_i(o, a))²] + pessimism.

    q_data (E, B); y (B,) the TD target; v_o the value the pessimism compares Q(o, a) with:
    * (E, B), one per critic — ATAC's relative term, Σ_i E[π(o)ᵀQ_i(o) − Q_i(o, a)], each critic
      against itself (``pessimism_value="online"``, the default);
    * (B,) — the paper's printed E[V^π(o) − Q(o, a)] with V^π of Eq. V (it mixes in Q̄, which carries
      no gradient) and Q(o, a) = min_i Q_i(o, a) (``pessimism_value="mixed"``).
    Returns (J(Q), Bellman term without β, pessimism term).
    """
    bell = bellman_loss(q_data, y)
    pess = pessimism(q_data if v_o.dim() == 2 else q_data.min(0).values, v_o, sign)
    return beta * bell + pess, bell, pess


def double_q_target(reward: torch.Tensor, done: torch.Tensor, gamma: float, q_next_online: torch.Tensor,
                    q_next_target: torch.Tensor) -> torch.Tensor:
    """Double DQN's y = r + γ(1 − done)·min_i Q̄_i(o', a*), a* = argmax_a mean_i Q_i(o', a) (as d3rlpy's
    ``DiscreteCQL``: the online ensemble mean chooses, the target ensemble's minimum values).
    q_next_online, q_next_target: (E, B, A) → (B,)."""
    a_star = q_next_online.mean(0).argmax(-1)
    return td_target(reward, done, gamma, gather_actions(q_next_target.min(0).values, a_star))


def entropy(logits: torch.Tensor) -> torch.Tensor:
    """H[π(o)] = −Σ_a π log π, (B, A) → (B,)."""
    logp = F.log_softmax(logits, -1)
    return -(logp.exp() * logp).sum(-1)


def actor_loss(entropy_: torch.Tensor, v_o: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """J(π) = E[−α·H[π(o)] − V^π(o)] → scalar.

    The paper prints E[α·H − V^π]; minimising that would *lower* the entropy, against its own words
    ("keeping a reasonable entropy") and against J(α) below, which lowers α when H > H̄ — a
    stabilising feedback only when α rewards entropy. So the entropy enters as SAC's bonus.
    """
    return (-alpha * entropy_ - v_o).mean()


def alpha_loss(alpha: torch.Tensor, entropy_: torch.Tensor, target_entropy: float) -> torch.Tensor:
    """Eq. J(α) = E[α·H[π(o)] − α·H̄] (H detached by the caller): α falls while H > H̄, rises below."""
    return (alpha * (entropy_ - target_entropy)).mean()


def shift_loss(shift_range: torch.Tensor, nd: torch.Tensor, nd_target: float) -> torch.Tensor:
    """Eq. J(S) = −S·(ND − ND̄) (ND detached): S grows while the gradient is rougher than ND̄."""
    return -shift_range * (nd.detach() - nd_target)


def imitation_loss(logits: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """J_im(π) = −E[log π(o, a)], the negative log-likelihood.

    The paper prints E[log π(o, a)] "minimised"; that would push the data actions' probability to zero.
    Imitation maximises the log-likelihood, so we minimise its negative.
    """
    return F.cross_entropy(logits, action.long())


# ----------------------------------------------------------------------------------------------
# Transition weights (Eqs. transition weight, sample probability)
# ----------------------------------------------------------------------------------------------


def transition_weight_update(f: torch.Tensor, idx: torch.Tensor, td_abs: torch.Tensor, tau: float,
                             eps1: float, eps2: float) -> torch.Tensor:
    """Eq. transition weight, f_i ← (1 − τ)·f_i + τ·min(|δ_i| + ε1, ε2), for the sampled i.

    f (N,); idx (B,) sampled indices, possibly repeated; td_abs (B,) |δ_TD| of each sampled row.
    A transition drawn several times in one batch is updated *once*, with the mean |δ| of its
    occurrences (its rows see the same network, so they differ only by the A-LIX shift), so the update
    does not depend on the order of rows. Everything stays on the device: no host synchronisation.
    """
    total = torch.zeros_like(f).index_add_(0, idx, td_abs.to(f.dtype))
    count = torch.zeros_like(f).index_add_(0, idx, torch.ones_like(td_abs, dtype=f.dtype))
    mean_td = total / count.clamp(min=1.0)
    new = (1.0 - tau) * f + tau * torch.clamp(mean_td + eps1, max=eps2)
    return torch.where(count > 0, new, f)


def sample_probabilities(f: torch.Tensor, k: float) -> torch.Tensor:
    """Eq. sample probability, p(i) = f_i^k / Σ_j f_j^k, (N,) → (N,)."""
    fk = f.pow(k)
    return fk / fk.sum()


# ----------------------------------------------------------------------------------------------
# Baselines
# ----------------------------------------------------------------------------------------------


def huber(x: torch.Tensor) -> torch.Tensor:
    """Elementwise Huber loss with δ = 1 (the TD loss of DQN, discrete BCQ and d3rlpy's CQL)."""
    return F.huber_loss(x, torch.zeros_like(x), reduction="none", delta=1.0)


def cql_conservative_term(q: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """CQL(H): E[log Σ_a exp Q(o, a) − Q(o, a_data)], q (E, B, A) → scalar summed over critics:
    the conservative pessimism with the soft maximum log Σ_a exp Q(o, a) as V(o)."""
    return pessimism(gather_actions(q, action), torch.logsumexp(q, -1))


def bcq_action_mask(logits: torch.Tensor, threshold: float) -> torch.Tensor:
    """Discrete BCQ's filter: keep a where G(a|o) / max_a' G(a'|o) > τ, (B, A) → bool (B, A).

    Computed on log-probabilities (log G(a) − max log G > log τ) to avoid underflow; the most likely
    action always passes, so the argmax over kept actions is never empty.
    """
    logp = F.log_softmax(logits, -1)
    return (logp - logp.max(-1, keepdim=True).values) > torch.log(torch.tensor(threshold, device=logits.device))


def masked_argmax(q: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """argmax_a of q (B, A) over the actions where mask is true → (B,) int64."""
    return torch.where(mask, q, torch.finfo(q.dtype).min).argmax(-1)


def bcq_imitation_loss(logits: torch.Tensor, action: torch.Tensor, logit_reg: float) -> torch.Tensor:
    """Discrete BCQ's generative-model loss: NLL + logit_reg·E[logits²] (Fujimoto et al. 2019)."""
    return F.cross_entropy(logits, action.long()) + logit_reg * logits.square().mean()
