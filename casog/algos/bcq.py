"""Discrete BCQ (Fujimoto, Conti, Ghavamzadeh & Pineau 2019, "Benchmarking batch deep RL
algorithms"), on CASOG's encoder, trained 90k steps without pretraining (paper, "Performance").

The policy head is the generative model G(a|o), trained by imitation. Q-learning only bootstraps
through actions G finds plausible:

    A'(o') = {a : G(a|o') / max_a G(a|o') > τ_bcq},   a* = argmax_{a ∈ A'} Q(o', a)
    y = r + γ(1 − done)·Q̄(o', a*)
    loss = E[Σ_i Huber(y − Q_i(o, a))] + E[−log G(a|o)] + λ·E[logits²]

On our twin-Q head, Q = min_i Q_i (the deviation from the single-Q original is the ensemble).
The deployed policy is argmax over A'(o) of Q(o, ·).

``bcq_encoder``: "summed" (Fujimoto et al.'s shared network: the encoder learns from both losses) or
"imitation" (the encoder learns from G's loss alone, the Q head on detached features: the rule of
CASOG's ``pretrain_encoder="imitation"``, a departure, docs/algorithms.md).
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
class BCQLoss:
    critic: torch.Tensor  # Σ_i Huber TD
    imitation: torch.Tensor  # NLL + logit regulariser of G
    q_data: torch.Tensor
    td_abs: torch.Tensor
    allowed: torch.Tensor  # mean number of actions passing the filter at o'


class BCQ(Algorithm):
    name = "bcq"
    # G is an imitation model (Fujimoto et al. train it with the Q network's optimiser): it learns at
    # the imitation rate, not the RL actor's.
    actor_lr = "lr_imitation"

    def next_value(self, b: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """Q̄(o', a*) (B,) and the filter's mean allowed-action count, without gradient."""
        with torch.no_grad():
            feat_n = self.net.features(b.next_x, b.action)
            mask = L.bcq_action_mask(self.net.policy_logits(feat_n), self.cfg.bcq_threshold)  # (B, A)
            a_star = L.masked_argmax(self.net.q_values(feat_n).min(0).values, mask)
            q_bar = self.target.q_values(self.target.features(b.next_x, b.action)).min(0).values
            return L.gather_actions(q_bar, a_star), mask.float().sum(-1).mean()

    def compute(self, b: Batch, phase: str):
        feat = self.net.features(b.x, b.prev_action)
        q_in = feat.detach() if self.cfg.bcq_encoder == "imitation" else feat
        q_data = L.gather_actions(self.net.q_values(q_in), b.action)  # (E, B)
        v_next, allowed = self.next_value(b)
        y = L.td_target(b.reward, b.done, self.cfg.gamma, v_next)
        critic = L.huber(y - q_data).sum(0).mean()
        imitation = L.bcq_imitation_loss(self.net.policy_logits(feat), b.action, self.cfg.bcq_logit_reg)
        td_rows = (y - q_data.min(0).values).detach().abs()
        loss = BCQLoss(critic, imitation, q_data.min(0).values.mean(), td_rows.mean(), allowed)
        return loss, critic + imitation, td_rows

    def update(self, b: Batch, phase: str):
        loss, total, _ = self.compute_fn(b, phase)
        self.step(total)
        self.update_target()
        return loss, None

    @torch.no_grad()
    def td_error(self, b: Batch) -> torch.Tensor:
        was = self.net.training
        self.net.eval()
        q_data = L.gather_actions(self.net.q_values(self.net.features(b.x, b.prev_action)).min(0).values,
                                  b.action)
        v_next, _ = self.next_value(b)
        self.net.train(was)
        return L.td_target(b.reward, b.done, self.cfg.gamma, v_next) - q_data

    @staticmethod
    def action_probs(net: CasogNet, feat: torch.Tensor, cfg: Any = None) -> torch.Tensor:
        """softmax of Q over the filtered actions (zero elsewhere); its argmax is BCQ's greedy action."""
        threshold = 0.3 if cfg is None else cfg.bcq_threshold
        mask = L.bcq_action_mask(net.policy_logits(feat), threshold)
        q = net.q_values(feat).min(0).values
        return F.softmax(torch.where(mask, q, torch.finfo(q.dtype).min), -1)
