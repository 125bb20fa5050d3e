"""Prioritised sampling by transition weights (paper, Eqs. transition weight and sample probability).

f_i starts at ε2 (so sampling starts uniform), is frozen during pretraining, and after each offline RL
step moves towards min(|δ_TD| + ε1, ε2) for the transitions just sampled. Sampling draws with
replacement from p(i) ∝ f_i^k with ``torch.multinomial`` on the device. As the paper, and unlike
PER (Schaul et al.), the losses carry no importance-sampling correction.
"""

from __future__ import annotations

import torch

from casog.algos.losses import sample_probabilities, transition_weight_update


class TransitionSampler:
    """Uniform (``prioritised=False``) or weight-proportional sampling of transition indices."""

    def __init__(self, n: int, device: torch.device, prioritised: bool = True, eps1: float = 1.0,
                 eps2: float = 20.0, tau: float = 0.1, k: float = 1.0):
        self.n = n
        self.prioritised = prioritised
        self.eps1, self.eps2, self.tau, self.k = eps1, eps2, tau, k
        self.weights = torch.full((n,), float(eps2), device=device)  # f, (N,) float32

    def sample(self, batch_size: int) -> torch.Tensor:
        """(B,) int64 indices, with replacement."""
        if not self.prioritised:
            return torch.randint(self.n, (batch_size,), device=self.weights.device)
        # multinomial normalises itself; f^k is enough (p(i) = f_i^k / Σ f^k).
        return torch.multinomial(self.weights.pow(self.k), batch_size, replacement=True)

    def probabilities(self) -> torch.Tensor:
        return sample_probabilities(self.weights, self.k)

    def update(self, idx: torch.Tensor, td_abs: torch.Tensor) -> None:
        """Move the sampled transitions' weights towards their new |δ_TD| (once per unique index)."""
        if self.prioritised:
            self.weights = transition_weight_update(self.weights, idx, td_abs.float(), self.tau,
                                                    self.eps1, self.eps2)
