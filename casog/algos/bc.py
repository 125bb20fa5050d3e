"""Behaviour cloning (paper, "Performance of CASOG"): the policy head and encoder trained by
J_im(π) = −E[log π(o, a)] on the successful deliveries only. The trainer splits those episodes 4:1
into training and validation and keeps the parameters with the best validation NLL.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from casog.algos import losses as L
from casog.algos.base import Algorithm, Batch


@dataclass(frozen=True)
class BCLoss:
    imitation: torch.Tensor  # J_im, NLL
    entropy: torch.Tensor
    accuracy: torch.Tensor  # fraction of rows whose argmax π is the data action


class BC(Algorithm):
    name = "bc"
    has_q = False
    actor_lr = "lr_imitation"  # BC is imitation: its policy head learns at the imitation rate

    def compute(self, b: Batch, phase: str) -> tuple[BCLoss, torch.Tensor, None]:
        logits = self.net.policy_logits(self.net.features(b.x, b.prev_action))  # (B, A)
        j_im = L.imitation_loss(logits, b.action)
        acc = (logits.argmax(-1) == b.action).float().mean()
        return BCLoss(j_im, L.entropy(logits).mean(), acc), j_im, None

    def update(self, b: Batch, phase: str):
        loss, total, _ = self.compute_fn(b, phase)
        self.step(total)
        return loss, None

    @torch.no_grad()
    def validation_nll(self, b: Batch) -> torch.Tensor:
        """Summed NLL of a validation batch (eval mode), to be divided by the row count."""
        was = self.net.training
        self.net.eval()
        logits = self.net.policy_logits(self.net.features(b.x, b.prev_action))
        self.net.train(was)
        return F.cross_entropy(logits, b.action, reduction="sum")

    def td_error(self, b: Batch) -> torch.Tensor:
        raise ValueError("BC has no Q-function, so no TD error")
