"""A trained policy: load a run folder, act on observations (one or a batch of environments).

    policy = load_policy("runs/casog-s0")            # greedy (argmax) by default
    policy = load_policy("runs/casog-s0", selection="sampled", seed=0)   # or draws from π
    action, probs = policy.act(obs, prev_obs, prev_action)
    actions, probs = policy.act_batch(obs_b, prev_obs_b, prev_actions_b)   # (N,), (N, 10)

Observations are the simulator's uint8 (2, H, W) [vessel, wire] masks (bool/float work too). At an
episode's first step pass ``prev_obs=None, prev_action=None``: o_0 = o_1 and a_0 = the start token
(paper, "Network structure"). ``probs`` is the policy's distribution: π for CASOG and BC, softmax(Q)
for CQL, softmax(Q) over the actions BCQ's filter keeps for BCQ. How the action is picked from it
(``casog.evaluate.SELECTIONS``): ``greedy``, its argmax (the paper's evaluation); ``sampled``, a draw;
``controls``, the per-control mode (:func:`controls_mode`).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from casog.algos import ALGORITHMS
from casog.evaluate import SELECTIONS
from casog.nets import CasogNet
from casog.sim.actions import START_ACTION
from casog.train.checkpoint import load_model_tensors
from casog.train.config import TrainConfig

N_ROTATIONS = 5
"""The right stick's settings: none, slow CW, fast CW, slow CCW, fast CCW (``casog.sim.actions``: index =
5·translation + rotation)."""


def controls_mode(p: torch.Tensor) -> torch.Tensor:
    """(N, 10) action probabilities → (N,) the **per-control mode**: each gamepad control picked by its
    own marginal, not by the joint argmax. The translation b = argmax_b Σ_r π(b, r); then rotate iff
    Σ_{r≠0} π(b, r) > π(b, 0); then the direction (CW: r ∈ {1, 2}, CCW: {3, 4}) of the larger mass; then
    its speed of the larger probability. Where the volunteers rotate while retracting but spread the
    rotation over four actions, "backward without rotation" can be the joint argmax while most of π's
    mass on retracting rotates (docs/results/pilots.md, (12)–(13))."""
    q = p.reshape(-1, 2, N_ROTATIONS)
    b = q.sum(-1).argmax(-1)
    r = q[torch.arange(len(q), device=p.device), b]  # (N, 5): π(b*, ·)
    rotate = r[:, 1:].sum(-1) > r[:, 0]
    ccw = r[:, 3:].sum(-1) > r[:, 1:3].sum(-1)
    pair = torch.where(ccw[:, None], r[:, 3:], r[:, 1:3])
    rot = torch.where(rotate, 1 + 2 * ccw.long() + pair.argmax(-1), 0)
    return N_ROTATIONS * b + rot


class Policy:
    def __init__(self, net: CasogNet, cfg: TrainConfig, device: torch.device | str = "cpu",
                 selection: str = "greedy", seed: int | None = None):
        if selection not in SELECTIONS:
            raise ValueError(f"selection must be one of {SELECTIONS}, not {selection!r}")
        self.device = torch.device(device)
        self.net = net.to(self.device).eval()
        self.cfg = cfg
        self.selection = selection
        self._probs = ALGORITHMS[cfg.family].action_probs
        self.generator = torch.Generator(self.device)
        self.generator.manual_seed(seed if seed is not None else cfg.seed)

    @classmethod
    def load(cls, model_dir: str | os.PathLike, device: torch.device | str = "cpu", selection: str = "greedy",
             seed: int | None = None) -> Policy:
        tensors, d = load_model_tensors(Path(model_dir), device)
        cfg = TrainConfig.from_dict(d)
        net = CasogNet(cfg.net)
        net.load_state_dict(tensors)
        return cls(net, cfg, device, selection, seed)

    @property
    def image_shape(self) -> tuple[int, int]:
        return self.cfg.net.image_shape

    @property
    def observation(self) -> str:
        """What the network sees (``casog.sim.observation``): "paper" or "target"."""
        return self.cfg.net.observation

    @torch.no_grad()
    def probs(self, obs, prev_obs=None, prev_action=None) -> torch.Tensor:
        """Action distribution (N, 10) for batched inputs (N, C, H, W), (N, C, H, W) | None, (N,) | None;
        C = 2 ([vessel, wire]) or, for an ``observation="target"`` network, 3 ([vessel, wire, target])."""
        obs = torch.as_tensor(np.asarray(obs) if not torch.is_tensor(obs) else obs, device=self.device)
        c = self.cfg.net.obs_channels
        if obs.dim() != 4 or tuple(obs.shape[1:]) != (c, *self.image_shape):
            raise ValueError(f"obs must be (N, {c}, {self.image_shape[0]}, {self.image_shape[1]}), "
                             f"got {tuple(obs.shape)}")
        prev = obs if prev_obs is None else torch.as_tensor(
            np.asarray(prev_obs) if not torch.is_tensor(prev_obs) else prev_obs, device=self.device)
        if prev.shape != obs.shape:
            raise ValueError(f"prev_obs shape {tuple(prev.shape)} differs from obs {tuple(obs.shape)}")
        if prev_action is None:
            pa = torch.full((obs.shape[0],), START_ACTION, dtype=torch.int64, device=self.device)
        else:
            pa = torch.as_tensor(np.asarray(prev_action), dtype=torch.int64, device=self.device).reshape(-1)
            pa = torch.where(pa < 0, START_ACTION, pa)  # −1 also marks "no previous action"
        feat = self.net.features(self.net.preprocess(obs, prev), pa)
        return self._probs(self.net, feat, self.cfg)

    def act_batch(self, obs, prev_obs=None, prev_action=None) -> tuple[np.ndarray, np.ndarray]:
        """Actions (N,) int64 and probabilities (N, 10) float32 for N environments at once."""
        p = self.probs(obs, prev_obs, prev_action)
        if self.selection == "sampled":
            a = torch.multinomial(p, 1, generator=self.generator).squeeze(1)
        elif self.selection == "controls":
            a = controls_mode(p)
        else:
            a = p.argmax(-1)
        return a.cpu().numpy(), p.float().cpu().numpy()

    def act(self, obs, prev_obs=None, prev_action: int | None = None) -> tuple[int, np.ndarray]:
        """One environment: obs (2, H, W) → (action, probs (10,))."""
        prev_b = None if prev_obs is None else np.asarray(prev_obs)[None]
        pa = None if prev_action is None else [prev_action]
        a, p = self.act_batch(np.asarray(obs)[None], prev_b, pa)
        return int(a[0]), p[0]


def load_policy(model_dir: str | os.PathLike, device: torch.device | str = "cpu", selection: str = "greedy",
                seed: int | None = None) -> Policy:
    return Policy.load(model_dir, device, selection, seed)
