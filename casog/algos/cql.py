"""Discrete CQL (Kumar et al. 2020, CQL(H) on a DQN; as d3rlpy's ``DiscreteCQL``), on CASOG's encoder.

    y = r + γ(1 − done)·min_i Q̄_i(o', a*),  a* = argmax_a' mean_i Q_i(o', a')   (double DQN, as d3rlpy)
    loss = E[Σ_i Huber(y − Q_i(o, a))] + α_cql·Σ_i E[log Σ_a exp Q_i(o, a) − Q_i(o, a_data)]

"CQL has the same imitation pretraining steps and offline RL training steps as CASOG" (paper): in
pretraining the policy head and encoder also minimise J_im(π) (with their own Adam, as CASOG), so the
encoder starts from the same kind of imitation features as CASOG; the Q head is trained by the CQL
loss in both phases. The
deployed policy is greedy in Q = min_i Q_i; the policy head is not used after pretraining.

CQL reads CASOG's two encoder switches, so that "the same imitation pretraining" can mean the same
encoder rule too: ``pretrain_encoder="imitation"`` keeps the CQL loss out of the encoder in pretraining
(the Q head learns on detached features, the encoder from J_im alone), ``rl_encoder="frozen"`` keeps
every loss out of it in offline RL (``Algorithm.encode``, CASOG's rule). They come from the preset:
the paper's form ("summed", "critic") at ``paper``, CASOG's departures at ``cpu`` (docs/algorithms.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F

from casog.algos import losses as L
from casog.algos.base import Algorithm, Batch
from casog.nets import CasogNet


@dataclass(frozen=True)
class CQLLoss:
    critic: torch.Tensor  # TD + α_cql·conservative
    td_loss: torch.Tensor
    conservative: torch.Tensor  # logsumexp Q − Q(o, a)
    imitation: torch.Tensor | None  # J_im (pretraining)
    q_data: torch.Tensor
    td_abs: torch.Tensor


class CQL(Algorithm):
    name = "cql"
    uses_pretraining = True
    reads_rl_encoder = True

    def target_value(self, b: Batch, q_next_online: torch.Tensor) -> torch.Tensor:
        """Double DQN's target (as d3rlpy): the online Q at o' chooses a*, Q̄ values it."""
        with torch.no_grad():
            q_next_target = self.target.q_values(self.target_features(b, len(b)))
            return L.double_q_target(b.reward, b.done, self.cfg.gamma, q_next_online.detach(), q_next_target)

    def compute(self, b: Batch, phase: str):
        n = len(b)
        pretrain = phase == "pretrain"
        if pretrain and self.cfg.critic_steps:  # pretrain_critic="after": J(Q) comes later
            return self.imitation_only(b)
        # ("critic", pretrain_critic="after": the CQL loss alone on the frozen encoder's features.)
        # One online forward over [o_t; o_{t+1}]: rows [B:] only choose the target's action.
        feat, q_in = self.encode(b, pretrain)
        q_all = self.net.q_values(q_in)  # (E, 2B, A)
        q = q_all[:, :n]
        q_data = L.gather_actions(q, b.action)  # (E, B)
        y = self.target_value(b, q_all[:, n:])
        td_loss = L.huber(y - q_data).sum(0).mean()
        cons = L.cql_conservative_term(q, b.action)
        critic = td_loss + self.cfg.cql_alpha * cons
        j_im = L.imitation_loss(self.net.policy_logits(feat[:n]), b.action) if pretrain else None
        total = critic  # J_im, in pretraining, goes through the imitation optimiser (update)
        td_rows = (y - q_data.min(0).values).detach().abs()
        return CQLLoss(critic, td_loss, cons, j_im, q_data.min(0).values.mean(), td_rows.mean()), total, td_rows

    def update(self, b: Batch, phase: str):
        loss, total, _ = self.compute_fn(b, phase)
        if phase == "pretrain":
            self.step_pretrain(loss.imitation, total)
        else:
            self.step(total)
        self.update_target()
        return loss, None

    @torch.no_grad()
    def td_error(self, b: Batch) -> torch.Tensor:
        was = self.net.training
        self.net.eval()
        n = len(b)
        q_all = self.net.q_values(self.online_features(b))
        self.net.train(was)
        return self.target_value(b, q_all[:, n:]) - L.gather_actions(q_all[:, :n].min(0).values, b.action)

    @staticmethod
    def action_probs(net: CasogNet, feat: torch.Tensor, cfg: Any = None) -> torch.Tensor:
        """softmax of Q = min_i Q_i; its argmax is the greedy CQL action."""
        return F.softmax(net.q_values(feat).min(0).values, -1)
