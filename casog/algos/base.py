"""What every algorithm shares: the batch layout, the network and its target, the optimisers, the
target update and the one logging path for loss values.

An algorithm is a small class with ``compute(batch, phase) -> Loss`` (the forward pass and the pure
losses of casog/algos/losses.py, graph attached, nothing stepped) and ``update(batch, phase)`` (one
optimisation step). Keeping them apart lets tests backpropagate a single term, and lets
``torch.compile`` wrap ``compute`` alone.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, fields
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from casog.algos import losses as L
from casog.kernels import kernel_available
from casog.nets import CasogNet, NetConfig, param_groups

PHASES = ("pretrain", "critic", "rl")  # "critic": pretraining's J(Q) steps after imitation (pretrain_critic)


@dataclass(frozen=True)
class Batch:
    """One sampled batch, already on the device and unpacked (see casog/train/data.py)."""

    obs: torch.Tensor | None  # (2B, 4, H, W) network input: rows [:B] o_t = [o_t, o_{t−1}], rows [B:] o_{t+1} = [o_{t+1}, o_t]
    prev_action: torch.Tensor  # (B,) int64 a_{t−1}, 10 = start
    action: torch.Tensor  # (B,) int64 a_t
    reward: torch.Tensor  # (B,) float32 r_t
    done: torch.Tensor  # (B,) bool: o_{t+1} terminal
    idx: torch.Tensor  # (B,) int64 transition indices (for the transition weights)
    # (2B, F) the frozen encoder's features of the same rows, from a FeatureTable (casog/train/data.py);
    # such a batch carries no images (obs is None).
    feat: torch.Tensor | None = None

    def __len__(self) -> int:
        return int(self.action.shape[0])

    @property
    def input_actions(self) -> torch.Tensor:
        """(2B,) the action each row of ``obs`` is encoded with: a_{t−1} for o_t, a_t for o_{t+1}."""
        return torch.cat([self.prev_action, self.action])

    @property
    def x(self) -> torch.Tensor:
        """(B, 4, H, W) the input at o_t (a view)."""
        return self.obs[: len(self)]

    @property
    def next_x(self) -> torch.Tensor:
        """(B, 4, H, W) the input at o_{t+1} (a view)."""
        return self.obs[len(self):]


@dataclass(frozen=True)
class ImitationLoss:
    """A pretraining step of J_im alone (``pretrain_critic="after"``: the critic's steps come later)."""

    imitation: torch.Tensor  # J_im
    entropy: torch.Tensor  # E[H[π(o)]]
    nd: torch.Tensor | None = None  # ND at the last A-LIX layer (set by update, after backward)
    shift: torch.Tensor | None = None  # S, pixels
    shift_loss: torch.Tensor | None = None  # J(S) (alix_adapt="encoder")


def loss_dict(loss: Any) -> dict[str, torch.Tensor]:
    """The one logging path: a frozen loss dataclass → {name: detached float32 scalar}, None fields
    (terms a phase does not have) left out. Not ``dataclasses.asdict``: it would deep-copy tensors."""
    return {f.name: getattr(loss, f.name).detach().float()
            for f in fields(loss) if getattr(loss, f.name) is not None}


def ema_update_(target: list[torch.Tensor], online: list[torch.Tensor], rate: float) -> None:
    """Q̄ ← (1 − rate)·Q̄ + rate·Q, for all parameters in one fused lerp."""
    with torch.no_grad():
        torch._foreach_lerp_(target, online, rate)


def make_adam(groups: list[dict], device: torch.device) -> torch.optim.Adam:
    groups = [g for g in groups if g["params"]]
    # The fused kernel exists for CPU and CUDA in our torch; it saves one pass over every tensor.
    return torch.optim.Adam(groups, fused=device.type in ("cpu", "cuda"))


class Algorithm:
    """Common state: ``net`` (trained), ``target`` (EMA of the encoder and Q head, always in eval
    mode), one Adam with the paper's three learning rates, and the algorithm-specific extras."""

    name = "base"
    has_q = True
    uses_transition_weights = False
    uses_pretraining = False  # has an imitation pretraining loop besides its main loss
    reads_rl_encoder = False  # trains its offline-RL loop through ``encode`` (reads rl_encoder)
    actor_lr = "lr_actor"  # the config field that sets the policy head's rate in the main Adam

    def __init__(self, cfg: Any, net_cfg: NetConfig, device: torch.device):
        self.cfg = cfg
        self.device = device
        self.net = CasogNet(net_cfg).to(device)
        self.target = copy.deepcopy(self.net).eval().requires_grad_(False)
        g = param_groups(self.net)
        self.extra: dict[str, nn.Parameter] = self.make_extra()
        self.optimizer = make_adam([
            {"params": g.encoder, "lr": cfg.lr_encoder, "name": "encoder"},
            {"params": g.critic, "lr": cfg.lr_critic, "name": "critic"},
            {"params": g.actor, "lr": getattr(cfg, self.actor_lr), "name": "actor"},
            *({"params": [p], "lr": cfg.lr_alpha, "name": k} for k, p in self.extra.items()),
        ], device)
        self.optimizers: dict[str, torch.optim.Optimizer] = {"main": self.optimizer}
        # Pretraining (Algorithm 1, lines 3–8): J_im steps the policy head with its own Adam at
        # lr_imitation, so the RL loop keeps the paper's actor/critic rates. The encoder takes one Adam
        # step on ∇J_im + ∇J(Q) ("the gradient from policy is used to update the encoder together
        # with the gradient from Q-function", pretrain_encoder="summed"), or, with "separate", a step of
        # each loss with one Adam state per loss (Algorithm 1's two lines read literally).
        self._actor_params = g.actor
        self._separate = getattr(cfg, "pretrain_encoder", "summed") == "separate"
        self._imitation_params = (g.encoder + g.actor) if self._separate else g.actor
        if self.uses_pretraining:
            self.imitation_optimizer = make_adam([
                *([{"params": g.encoder, "lr": cfg.lr_encoder, "name": "encoder"}] if self._separate else []),
                {"params": g.actor, "lr": cfg.lr_imitation, "name": "actor"},
            ], device)
            self.optimizers["imitation"] = self.imitation_optimizer
        self._target_params = [p for n, p in self.target.named_parameters() if _averaged(n)]
        self._online_params = [p for n, p in self.net.named_parameters() if _averaged(n)]
        self.compute_fn = self.compute
        if getattr(cfg, "compile", False):
            kernel_available()  # asked eagerly once: the compiled graph reads the answer as a constant
            self.compute_fn = torch.compile(self.compute)

    # -- to override ---------------------------------------------------------------------------
    def make_extra(self) -> dict[str, nn.Parameter]:
        return {}

    def compute(self, batch: Batch, phase: str) -> Any:
        raise NotImplementedError

    def update(self, batch: Batch, phase: str) -> tuple[Any, torch.Tensor | None]:
        """One optimisation step; returns (loss values, |δ_TD| per row for the transition weights or None)."""
        raise NotImplementedError

    @torch.no_grad()
    def td_error(self, batch: Batch) -> torch.Tensor:
        """δ_TD per transition (B,), networks in eval mode (no A-LIX shift)."""
        raise NotImplementedError

    @staticmethod
    def action_probs(net: CasogNet, feat: torch.Tensor, cfg: Any = None) -> torch.Tensor:
        """The deployed policy's action distribution (B, A) from features; greedy = argmax."""
        return F.softmax(net.policy_logits(feat), -1)

    # -- shared --------------------------------------------------------------------------------
    @property
    def caches_rl_features(self) -> bool:
        """Whether the offline-RL loop may train on a FeatureTable: the encoder is frozen there
        (``rl_encoder="frozen"``, read by this algorithm) and nothing random runs in it (no A-LIX), so
        every transition's features are fixed for the whole phase (``rl_feature_cache``)."""
        c = self.cfg
        return self.reads_rl_encoder and c.rl_encoder == "frozen" and c.rl_feature_cache and self.net.alix is None

    def freeze_target_encoder(self) -> None:
        """Q̄'s encoder ← the frozen encoder, so that Q̄ reads the same cached features (with the online
        encoder fixed, its EMA would approach it anyway, by 0.95 per step at τ = 0.05)."""
        self.target.encoder.load_state_dict(self.net.encoder.state_dict())

    def encode(self, b: Batch, pretrain: bool) -> tuple[torch.Tensor, torch.Tensor]:
        """(features, the Q head's input) of ``b``'s rows under the encoder switches of CASOG and CQL:
        ``rl_encoder="frozen"`` runs the offline-RL forward without autograd (no loss trains the
        encoder), or takes the batch's cached features; ``pretrain_encoder="imitation"`` hands the Q
        head detached features in pretraining (the encoder learns from J_im alone). docs/algorithms.md."""
        if b.feat is not None:
            return b.feat, b.feat
        if pretrain and self.cfg.pretrain_encoder == "imitation":
            alix = self.net.alix
            if alix is None or not alix.training:
                # Only J_im(π(o_t)) reaches the encoder: the o_{t+1} rows need no backward (half the
                # encoder's backward would be zeros). With a shifting A-LIX both halves share one
                # forward, so that they share its random shift.
                n = len(b)
                feat_t = self.net.features(b.obs[:n], b.prev_action)
                with torch.no_grad():
                    feat_next = self.net.features(b.obs[n:], b.action)
                return torch.cat([feat_t, feat_next]), torch.cat([feat_t.detach(), feat_next])
            feat = self.net.features(b.obs, b.input_actions)
            return feat, feat.detach()
        with torch.set_grad_enabled(pretrain or self.cfg.rl_encoder == "critic"):
            feat = self.net.features(b.obs, b.input_actions)
        return feat, feat

    def imitation_only(self, b: Batch) -> tuple[ImitationLoss, None, None]:
        """``compute`` of a pretraining step with ``pretrain_critic="after"``: J_im(π(o_t)) alone, on the
        o_t rows (the encoder and π see exactly the gradient of the joint step, whose J(Q) reaches
        neither of them with ``pretrain_encoder="imitation"``). → (loss, no critic loss, no |δ|)."""
        logits = self.net.policy_logits(self.net.features(b.x, b.prev_action))
        return ImitationLoss(L.imitation_loss(logits, b.action), L.entropy(logits).mean()), None, None

    def target_features(self, b: Batch, start: int = 0) -> torch.Tensor:
        """Q̄'s features of ``b``'s rows from ``start`` on (no autograd: call under no_grad)."""
        if b.feat is not None:
            return b.feat[start:]
        return self.target.features(b.obs[start:], b.input_actions[start:])

    def online_features(self, b: Batch) -> torch.Tensor:
        """The online encoder's features of every row of ``b`` (cached ones where the batch has them)."""
        return b.feat if b.feat is not None else self.net.features(b.obs, b.input_actions)

    def step(self, total: torch.Tensor) -> None:
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        self.optimizer.step()

    def step_pretrain(self, j_im: torch.Tensor, rest: torch.Tensor | None) -> None:
        """Pretraining step: J_im → policy head (imitation Adam) and encoder; ``rest`` (J(Q)...) →
        its parameters with the main Adam; both gradients taken at the same parameters. The encoder
        gets the summed gradient in one main-Adam step ("summed"), or J_im's in the imitation Adam
        and J(Q)'s in the main one ("separate")."""
        if rest is None:  # J_im alone (pretrain_critic="after"): nothing else to step
            rest = j_im.new_zeros(())
        if self._separate:
            grads = torch.autograd.grad(j_im, self._imitation_params, retain_graph=True, allow_unused=True)
            self.step(rest)
            for p, g in zip(self._imitation_params, grads, strict=True):
                p.grad = g
            self.imitation_optimizer.step()
        else:
            self.optimizer.zero_grad(set_to_none=True)
            self.imitation_optimizer.zero_grad(set_to_none=True)
            (j_im + rest).backward()
            self.imitation_optimizer.step()
            for p in self._actor_params:  # the main Adam must not step the policy head again
                p.grad = None
            self.optimizer.step()
        self.imitation_optimizer.zero_grad(set_to_none=True)

    def update_target(self) -> None:
        ema_update_(self._target_params, self._online_params, self.cfg.target_ema)

    def train_mode(self) -> None:
        self.net.train()

    def state_tensors(self) -> dict[str, torch.Tensor]:
        """Everything but the optimisers, for a checkpoint (the online net under "net.")."""
        out = {f"net.{k}": v for k, v in self.net.state_dict().items()}
        out.update({f"target.{k}": v for k, v in self.target.state_dict().items()})
        out.update({f"extra.{k}": p.data for k, p in self.extra.items()})
        return out

    def load_state_tensors(self, t: dict[str, torch.Tensor]) -> None:
        self.net.load_state_dict({k[4:]: v for k, v in t.items() if k.startswith("net.")})
        self.target.load_state_dict({k[7:]: v for k, v in t.items() if k.startswith("target.")})
        with torch.no_grad():
            for k, p in self.extra.items():
                p.copy_(t[f"extra.{k}"])


def _averaged(name: str) -> bool:
    """Parameters the target Q̄ tracks: the encoder and the Q head (the "Q-function"), not π or S."""
    return not name.startswith("policy.") and "shift_param" not in name
