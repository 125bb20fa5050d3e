"""CASOG (paper, Algorithm 1): imitation pretraining, then conservative actor-critic with A-LIX and
prioritised transition weights. The ablations are configuration switches of this one class
(``per``, ``net.alix``, ``pretrain_steps``), never copies of it.

Per step (one forward over [o_t; o_{t+1}] of the online net, one of the target net):

* pretraining:  J_im(π) → encoder, policy (imitation Adam);  J(Q) → encoder, Q (main Adam);
  α, S and the transition weights frozen (S: ``alix_adapt="encoder"`` adapts it wherever the
  encoder learns, pretraining included). Both gradients are taken at the same parameters.
  (``pretrain_encoder="imitation"``: J(Q) → Q only, on detached features; with ``pretrain_critic=
  "after"`` too, J_im runs alone for the pretraining steps, then phase "critic" runs as many J(Q)
  steps on the final encoder's features, π frozen.)
* offline RL:   J(π) on detached features → policy only;  J(Q) → encoder, Q;  J(α) → α;
  then J(S) → S from the ND the critic's backward left at the last A-LIX layer.
  (``rl_encoder="frozen"``: no loss reaches the encoder; ``actor_imitation`` = λ adds λ·J_im to J(π);
  ``alix_pretrain=False``: the A-LIX layers shift in offline RL only.)

J(Q)'s pessimism is ATAC's relative term on each online critic, Σ_i E[π(o)ᵀQ_i(o) − Q_i(o, a)]
(``pessimism_value="online"``); ``"mixed"`` keeps the paper's V^π(o) of Eq. V, and ``"logsumexp"``
puts CQL(H)'s soft maximum log Σ_a exp Q_i(o, a) in place of π(o)ᵀQ_i(o) (docs/algorithms.md).

In offline RL the three losses share one backward: their parameter sets are disjoint (π sees
detached features and detached Q values, J(Q) sees a detached π), so this equals the sequential
updates of Algorithm 1 from the same sampled batch. After every critic step the Q head is projected
to an l2 ball (ATAC), then Q̄ ← lerp(Q̄, Q, 0.05).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from torch import nn

from casog.algos import losses as L
from casog.algos.base import Algorithm, Batch
from casog.nets import param_groups


@dataclass(frozen=True)
class CasogLoss:
    critic: torch.Tensor  # J(Q)
    bellman: torch.Tensor  # E[Σ_i (y − Q_i)²], before β
    pessimism: torch.Tensor
    imitation: torch.Tensor | None  # J_im (pretraining)
    actor: torch.Tensor | None  # J(π) (offline RL)
    alpha_loss: torch.Tensor | None  # J(α)
    entropy: torch.Tensor  # E[H[π(o)]]
    alpha: torch.Tensor
    q_data: torch.Tensor  # E[Q(o, a)]
    td_abs: torch.Tensor  # E|δ_TD| of the batch (sampled, so weighted by p(i))
    nd: torch.Tensor | None = None  # ND at the last A-LIX layer (set by update, after backward)
    shift: torch.Tensor | None = None  # S, pixels
    shift_loss: torch.Tensor | None = None  # J(S) (offline RL)


class Casog(Algorithm):
    name = "casog"
    uses_transition_weights = True
    uses_pretraining = True
    reads_rl_encoder = True

    def __init__(self, cfg, net_cfg, device):
        super().__init__(cfg, net_cfg, device)
        shift = param_groups(self.net).shift
        if shift:
            # Official A-LIX tunes S with its own Adam (lr 2e-3, β1 0.5); the paper gives no value.
            self.shift_optimizer = torch.optim.Adam(shift, lr=cfg.lr_shift, betas=(0.5, 0.999))
            self.optimizers["shift"] = self.shift_optimizer

    def make_extra(self) -> dict[str, nn.Parameter]:
        alpha0 = torch.tensor(float(self.cfg.alpha_init), device=self.device)
        return {"log_alpha": nn.Parameter(alpha0.log())}

    @property
    def alpha(self) -> torch.Tensor:
        return self.extra["log_alpha"].exp()

    def compute(self, b: Batch, phase: str) -> tuple[CasogLoss, torch.Tensor, torch.Tensor]:
        """→ (loss values, the scalar the main optimiser backpropagates, |δ_TD| per row (B,))."""
        cfg, net = self.cfg, self.net
        n = len(b)
        pretrain = phase == "pretrain"
        if pretrain and cfg.critic_steps:  # pretrain_critic="after": J(Q) comes later
            return self.imitation_only(b)
        critic_only = phase == "critic"  # pretraining's J(Q) after imitation: π, α, S, weights frozen
        # Rows [:B] are o_t, [B:] o_{t+1}. The encoder switches (rl_encoder="frozen",
        # pretrain_encoder="imitation": departures, docs/algorithms.md); with "imitation" the Q head
        # still learns J(Q) on the features.
        feat, q_in = self.encode(b, pretrain)  # (2B, F) each
        q = net.q_values(q_in)  # (E, 2B, A)
        # Q̄ at o_{t+1} is always needed (the TD target); at o_t only by J(π) and the "mixed" pessimism.
        start = n if (pretrain or critic_only) and cfg.pessimism_value != "mixed" else 0
        with torch.no_grad():
            q_bar = self.target.q_values(self.target_features(b, start)).min(0).values
        q_bar_next, q_bar_o = q_bar[-n:], (q_bar[:n] if start == 0 else None)  # (B, A) each
        # Pretraining trains the encoder with the imitation gradient too; in offline RL the policy
        # gradient is kept out of the encoder (SAC-AE) by detaching its input.
        logits = net.policy_logits(feat if pretrain else feat.detach())  # (2B, A)
        pi = F.softmax(logits, -1).detach()
        q_min = q.min(0).values  # (2B, A), Eq. clipped Q

        # J(Q). With residual_gradient (ATAC's double-Q residual), the online half of V^π(o') keeps
        # its gradient; otherwise V^π(o') is a fixed target.
        q_next = q_min[n:] if cfg.residual_gradient else q_min[n:].detach()
        y = L.td_target(b.reward, b.done, cfg.gamma, L.v_pi(pi[n:], q_bar_next, q_next, cfg.w))  # (B,)
        q_data = L.gather_actions(q[:, :n], b.action)  # (E, B)
        if cfg.pessimism_value == "online":  # ATAC: each critic's π(o)ᵀQ_i(o) against its Q_i(o, a)
            v_o = L.expected_q(pi[:n], q[:, :n])  # (E, B)
        elif cfg.pessimism_value == "logsumexp":  # CQL(H): each critic's soft maximum over all actions
            v_o = torch.logsumexp(q[:, :n], -1)  # (E, B)
        else:  # "mixed": the paper's V^π(o) of Eq. V, whose Q̄ half carries no gradient
            v_o = L.v_pi(pi[:n], q_bar_o, q_min[:n], cfg.w)  # (B,)
        j_q, bell, pess = L.critic_loss(q_data, y, v_o, cfg.beta, cfg.pessimism_sign)
        td_rows = (y - q_data.min(0).values).detach().abs()

        h = L.entropy(logits[:n])  # (B,)
        alpha = self.alpha
        if pretrain or critic_only:
            j_im = L.imitation_loss(logits[:n], b.action) if pretrain else None
            j_pi = j_alpha = None
            total = j_q  # J_im goes through the imitation optimiser (update)
        else:
            j_im = None  # set below when actor_imitation > 0
            probs = F.softmax(logits[:n], -1)
            v_pi_actor = L.v_pi(probs, q_bar_o, q_min[:n].detach(), cfg.w)  # gradient to π only
            j_pi = L.actor_loss(h, v_pi_actor, alpha.detach())
            if cfg.actor_imitation:  # TD3+BC's behaviour term (a departure, docs/algorithms.md)
                j_im = L.imitation_loss(logits[:n], b.action)
                j_pi = j_pi + cfg.actor_imitation * j_im
            j_alpha = L.alpha_loss(alpha, h.detach(), cfg.target_entropy)
            total = j_pi + j_q + j_alpha
        loss = CasogLoss(critic=j_q, bellman=bell, pessimism=pess, imitation=j_im, actor=j_pi,
                         alpha_loss=j_alpha, entropy=h.mean(), alpha=alpha.detach(),
                         q_data=q_data.min(0).values.mean(), td_abs=td_rows.mean())
        return loss, total, td_rows

    def update(self, b: Batch, phase: str):
        alix = self.net.alix
        if alix is not None:
            alix.nd = None  # measured afresh by this step's backward, if any reaches the layer
            # alix_pretrain=False: identity layers in pretraining (eval mode), the shift in offline RL.
            alix.train(phase == "rl" or self.cfg.alix_pretrain)
        loss, total, td_rows = self.compute_fn(b, phase)
        if phase == "pretrain":
            self.step_pretrain(loss.imitation, total)
        else:
            self.step(total)
        loss = self.adapt_shift(loss, phase)
        if total is None:  # J_im alone (pretrain_critic="after"): the critic has not moved
            self.update_target()
            return loss, None
        self.net.q.project_l2_(self.cfg.q_l2_bound)  # ATAC: after every critic step
        self.update_target()
        # Transition weights are frozen in pretraining (Algorithm 1).
        return loss, (td_rows if phase == "rl" else None)

    def adapt_shift(self, loss, phase: str):
        """J(S) = −S·(ND − ND̄) → S, from the ND that this step's backward left at the last A-LIX layer
        (``alix.nd``; None where no gradient reached the encoder: a frozen encoder, whose S has
        nothing to adapt). Taken in offline RL (``alix_adapt="rl"``, the paper: S frozen in
        pretraining) or after every step that trains the encoder (``"encoder"``). → ``loss`` with ND,
        S and J(S) logged."""
        alix = self.net.alix
        if alix is None or alix.nd is None:
            return loss
        j_s = None
        if phase == "rl" or self.cfg.alix_adapt == "encoder":
            j_s = L.shift_loss(alix.shift_range, alix.nd, self.cfg.nd_target)
            self.shift_optimizer.zero_grad(set_to_none=True)
            j_s.backward()
            self.shift_optimizer.step()
            alix.project_()
        return replace(loss, nd=alix.nd, shift=alix.shift_range.detach(), shift_loss=j_s)

    @torch.no_grad()
    def td_error(self, b: Batch) -> torch.Tensor:
        net, cfg = self.net, self.cfg
        was_training = net.training
        net.eval()
        n = len(b)
        feat = self.online_features(b)
        q_min = net.q_values(feat).min(0).values
        q_bar = self.target.q_values(self.target_features(b)).min(0).values
        pi = F.softmax(net.policy_logits(feat[n:]), -1)
        y = L.td_target(b.reward, b.done, cfg.gamma, L.v_pi(pi, q_bar[n:], q_min[n:], cfg.w))
        net.train(was_training)
        return y - L.gather_actions(q_min[:n], b.action)
