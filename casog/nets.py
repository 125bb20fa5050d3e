"""Networks of CASOG (paper, "Network structure"): a shared conv encoder with A-LIX, a policy head and
twin Q heads, all fed (o_t, o_{t-1}, a_{t-1}).

::

    o_t, o_{t-1}  (B, 2, H, W) each ──cat──▶ (B, 4, H, W) ──[max-pool ÷k]──▶ conv(16,s2) ─ReLU─A-LIX─▶
    conv(32,s2) ─ReLU─A-LIX─▶ conv(32,s1) ─ReLU─A-LIX─▶ conv(32,s1) ─ReLU─A-LIX*─▶ flatten ─┐
    a_{t-1} one-hot over 11 tokens ──────────────────────────────────────────────────────────┴▶ feat
    feat ─▶ policy MLP (256, 256) ─▶ logits (B, 10)
    feat ─▶ Q MLP, ensemble of 2 (256, 256) ─▶ (2, B, 10);   Q = min(Q1, Q2)   (Eq. clipped Q)

A-LIX follows official A-LIX's ``AllFeatTiedRegularizedEncoder``: one module (one shift range S)
applied after every conv layer, each application drawing its own shift; ND is measured only at the
last application (``*``), whose output gradient is what J(S) regulates. docs/algorithms.md gives
every choice the paper leaves open.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from casog.sim.actions import N_ACTION_TOKENS, N_ACTIONS


@dataclass(frozen=True)
class NetConfig:
    """Architecture of the shared encoder and the heads (defaults: the paper's table)."""

    image_shape: tuple[int, int] = (140, 140)
    """(H, W) of the observations as stored; the network sees them after ``downsample``."""
    downsample: int = 1
    """Max-pool factor applied on the device before the encoder (1 = full 140×140 input). Max, not
    mean, so that a 1-pixel guidewire stays a binary 1 in the smaller image."""
    channels: tuple[int, ...] = (16, 32, 32, 32)
    kernel: int = 3
    strides: tuple[int, ...] = (2, 2, 1, 1)
    hidden: int = 256
    """Units of each hidden layer of the policy and Q MLPs."""
    hidden_layers: int = 2
    """Hidden layers per MLP head (the table's "Number of layers of MLP")."""
    n_critics: int = 2
    """Ensemble size of the Q head: 2 gives the twin Q of Eq. clipped Q."""
    alix: bool = True
    """A-LIX after every conv layer; False for the casog-no-alix ablation (identity layers)."""
    shift_init: float = 1.25
    """Initial A-LIX shift range S in pixels (official A-LIX: normalised 0.5 of a 2.5-pixel maximum)."""
    shift_max: float = 2.5
    """S is clamped to [0, shift_max] pixels (official A-LIX: pad 2 → at most ±2.5 pixels)."""
    nd_denominator: str = "neighbourhood"
    """ND's normaliser: "neighbourhood" (official A-LIX: mean squared gradient of the 8 neighbours,
    the scale the target 0.535 was tuned on) or "centre" (the paper's printed ∇ẑ(c,h,w)²)."""
    bf16: bool = False
    """Run the conv part under bf16 autocast (CPU or CUDA); heads, ND and losses stay float32."""
    channels_last: bool = False
    """Feed the conv part in channels_last memory format."""

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> NetConfig:
        d = dict(d)
        for k in ("image_shape", "channels", "strides"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)

    @property
    def input_shape(self) -> tuple[int, int]:
        h, w = self.image_shape
        return h // self.downsample, w // self.downsample

    @property
    def conv_out_shape(self) -> tuple[int, int, int]:
        h, w = self.input_shape
        for s in self.strides:
            h, w = (h - self.kernel) // s + 1, (w - self.kernel) // s + 1
        return self.channels[-1], h, w

    @property
    def feature_dim(self) -> int:
        c, h, w = self.conv_out_shape
        return c * h * w + N_ACTION_TOKENS


# ---------------------------------------------------------------------------------------------
# A-LIX
# ---------------------------------------------------------------------------------------------


def neighbour_offsets() -> list[tuple[int, int]]:
    """The 8 spatial directions v of Eq. D (a 3×3 neighbourhood, as official A-LIX)."""
    return [(dh, dw) for dh in (-1, 0, 1) for dw in (-1, 0, 1) if (dh, dw) != (0, 0)]


def normalized_discontinuity(grad: torch.Tensor, denominator: str = "neighbourhood",
                             eps: float = 1e-20) -> torch.Tensor:
    """Modified normalised discontinuity score ND (Eqs. ND and D) of a gradient map, in float32.

    ``grad`` is ∇ẑ, (B, C, H, W). As official A-LIX, the batch-mean gradient is scored (the shift is
    shared across the batch, so this is the gradient map the shift smooths), and ND is the *mean* of
    log(1 + D/∇ẑ²) over (c, h, w), not the printed sum — only the mean is size-free, and the target
    0.535 is a mean. D(c,h,w) = E_v[(∂∇ẑ/∂v)²] over the 8 neighbours v (replicate padding at the
    border), the finite difference being g(neighbour) − g(centre).
    """
    g = grad.float().mean(0, keepdim=True)  # (1, C, H, W)
    _, _, h, w = g.shape
    gp = F.pad(g, (1, 1, 1, 1), mode="replicate")
    nb = torch.stack([gp[..., 1 + dh:1 + dh + h, 1 + dw:1 + dw + w] for dh, dw in neighbour_offsets()])
    d = (nb - g).square().mean(0)  # (1, C, H, W): E_v[(∂∇ẑ/∂v)²]
    if denominator == "neighbourhood":
        scale = nb.square().mean(0)
    elif denominator == "centre":
        scale = g.square()
    else:
        raise ValueError(f"nd_denominator must be 'neighbourhood' or 'centre', not {denominator!r}")
    return torch.log1p(d / (scale + eps)).mean()


class ALIX(nn.Module):
    """Adaptive Local Signal Mixing (paper Eq. A-LIX; Cetin et al. 2022).

    In training mode the input feature map z (B, C, H, W) is shifted by a random sub-pixel offset
    δ_h, δ_w ~ U[−S, S] (one offset shared by the whole batch, as official A-LIX) with bilinear
    interpolation: ẑ(c,h,w) mixes z at (⌊ĥ⌋|⌊ĥ⌋+1, ⌊ŵ⌋|⌊ŵ⌋+1) with ĥ = h + δ_h, ŵ = w + δ_w — the
    paper's four-term formula, written with ⌊·⌋+1 instead of ⌈·⌉ so that an integer ĥ does not zero
    all four weights. Positions outside the map read the replicated border. In eval mode ẑ = z.

    ``shift_range`` (S, pixels) is learned by J(S) = −S·(ND − ND̄) from the ND of the gradient at the
    output of a ``measure=True`` call, captured in float32 by a backward hook into ``self.nd``.
    """

    def __init__(self, shift_init: float = 1.25, shift_max: float = 2.5, nd_denominator: str = "neighbourhood"):
        super().__init__()
        if not 0 <= shift_init <= shift_max:
            raise ValueError(f"need 0 <= shift_init <= shift_max, got {shift_init}, {shift_max}")
        self.shift_max = float(shift_max)
        self.nd_denominator = nd_denominator
        # S is stored normalised to [0, 1] as official A-LIX; projected back after each step.
        self.shift_param = nn.Parameter(torch.tensor(shift_init / shift_max))
        self.pad = math.ceil(shift_max) + 1  # +1: a shift of shift_max still reads padded pixels
        self.nd: torch.Tensor | None = None  # ND of the last measured backward (float32 scalar)

    @property
    def shift_range(self) -> torch.Tensor:
        """S in pixels (a 0-dim tensor carrying the gradient to ``shift_param``)."""
        return self.shift_max * self.shift_param.clamp(0.0, 1.0)

    @torch.no_grad()
    def project_(self) -> None:
        """Clamp S to [0, shift_max] (call after every optimiser step on S)."""
        self.shift_param.clamp_(0.0, 1.0)

    def sample_shift(self, device: torch.device) -> torch.Tensor:
        """(δ_h, δ_w) ~ U[−S, S]², on the device (no host sync)."""
        s = self.shift_range.detach().to(device)
        return (2 * torch.rand(2, device=device) - 1) * s

    def forward(self, z: torch.Tensor, measure: bool = False, shift: torch.Tensor | None = None) -> torch.Tensor:
        if not self.training:
            return z
        if shift is None:
            shift = self.sample_shift(z.device)
        out = shift_bilinear(z, shift, self.pad)
        if measure and out.requires_grad:
            out.register_hook(self._capture_nd)
        return out

    def _capture_nd(self, grad: torch.Tensor) -> None:
        self.nd = normalized_discontinuity(grad.detach(), self.nd_denominator)

    def extra_repr(self) -> str:
        return f"shift_max={self.shift_max}, nd_denominator={self.nd_denominator!r}"


def shift_bilinear(z: torch.Tensor, shift: torch.Tensor, pad: int) -> torch.Tensor:
    """ẑ(c, h, w) = bilinear z(c, h + δ_h, w + δ_w), replicate border; (B, C, H, W) → same.

    Needs |δ| < pad. Implemented with ``grid_sample`` on the replicate-padded map (as official
    A-LIX): the sampling point of output pixel (h, w) is padded pixel (h + pad + δ_h, w + pad + δ_w),
    whose normalised coordinate under ``align_corners=False`` is (2·x + 1)/size − 1. Returns float32
    (float64 for float64 input); the next conv casts back under autocast.
    """
    b, _, h, w = z.shape
    # Sampling coordinates and weights in float32 (float64 for float64 input): a bf16 grid would place
    # the samples up to ~0.15 pixel off. Under autocast grid_sample runs in float32 anyway.
    gdt = torch.float64 if z.dtype == torch.float64 else torch.float32
    zp = F.pad(z.to(gdt), (pad, pad, pad, pad), mode="replicate")
    hp, wp = h + 2 * pad, w + 2 * pad
    shift = shift.to(gdt)
    ys = (2 * (torch.arange(h, device=z.device, dtype=gdt) + pad + shift[0]) + 1) / hp - 1
    xs = (2 * (torch.arange(w, device=z.device, dtype=gdt) + pad + shift[1]) + 1) / wp - 1
    grid = torch.stack(torch.broadcast_tensors(xs[None, :], ys[:, None]), dim=-1)  # (H, W, 2) as (x, y)
    grid = grid.unsqueeze(0).expand(b, h, w, 2)
    return F.grid_sample(zp, grid, mode="bilinear", padding_mode="border", align_corners=False)


# ---------------------------------------------------------------------------------------------
# Encoder and heads
# ---------------------------------------------------------------------------------------------


class Encoder(nn.Module):
    """(o_t, o_{t−1}) as 4 binary channels → flattened conv features (B, C·H'·W'), float32."""

    def __init__(self, cfg: NetConfig):
        super().__init__()
        self.cfg = cfg
        chans = (4, *cfg.channels)
        self.convs = nn.ModuleList(nn.Conv2d(chans[i], chans[i + 1], cfg.kernel, stride=cfg.strides[i])
                                   for i in range(len(cfg.channels)))
        self.alix = ALIX(cfg.shift_init, cfg.shift_max, cfg.nd_denominator) if cfg.alix else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # x: (B, 4, H, W) float in {0, 1}
        if self.cfg.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        device_type = x.device.type
        with torch.autocast(device_type, dtype=torch.bfloat16, enabled=self.cfg.bf16):
            last = len(self.convs) - 1
            for i, conv in enumerate(self.convs):
                x = F.relu(conv(x))
                if self.alix is not None:
                    x = self.alix(x, measure=i == last)
        return x.float().flatten(1)


class EnsembleMLP(nn.Module):
    """E independent MLPs evaluated as one: weights (E, in, out), so twin critics are one module.

    (B, in) or (E, B, in) → (E, B, out). Each member is initialised like ``nn.Linear``.
    """

    def __init__(self, in_dim: int, hidden: int, hidden_layers: int, out_dim: int, ensemble: int = 1):
        super().__init__()
        dims = [in_dim] + [hidden] * hidden_layers + [out_dim]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for d_in, d_out in zip(dims[:-1], dims[1:], strict=True):
            bound = 1 / math.sqrt(d_in)
            self.weights.append(nn.Parameter(torch.empty(ensemble, d_in, d_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(ensemble, 1, d_out).uniform_(-bound, bound)))
        self.ensemble = ensemble

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n = len(self.weights)
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            # (B, in) @ (E, in, out) broadcasts to (E, B, out) without copying x per member.
            x = torch.baddbmm(b, x, w) if x.dim() == 3 else torch.matmul(x, w) + b
            if i < n - 1:
                x = F.relu(x)
        return x

    @torch.no_grad()
    def project_l2_(self, bound: float) -> None:
        """ATAC's l2 projection: scale each layer's weight matrix, per member, into the ball ‖W‖_F ≤ bound."""
        if bound <= 0:
            return
        for w in self.weights:
            norm = w.flatten(1).norm(dim=1).view(-1, 1, 1)  # (E, 1, 1)
            w.mul_(torch.clamp(bound / norm, max=1.0))


def one_hot_action(prev_action: torch.Tensor) -> torch.Tensor:
    """a_{t−1} (B,) int in [0, 10] (10 = start token a_0) → (B, 11) float one-hot."""
    return F.one_hot(prev_action.long(), N_ACTION_TOKENS).float()


class CasogNet(nn.Module):
    """Shared encoder + policy head + ensemble Q head. The same network serves CASOG, BC, BCQ, CQL."""

    def __init__(self, cfg: NetConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or NetConfig()
        self.encoder = Encoder(cfg)
        self.policy = EnsembleMLP(cfg.feature_dim, cfg.hidden, cfg.hidden_layers, N_ACTIONS, 1)
        self.q = EnsembleMLP(cfg.feature_dim, cfg.hidden, cfg.hidden_layers, N_ACTIONS, cfg.n_critics)

    @property
    def alix(self) -> ALIX | None:
        return self.encoder.alix

    def preprocess(self, obs: torch.Tensor, prev_obs: torch.Tensor) -> torch.Tensor:
        """Two (B, 2, H, W) binary observations (any dtype) → (B, 4, H/k, W/k) float network input."""
        return self.prepare(torch.cat([obs, prev_obs], dim=1))

    def prepare(self, x: torch.Tensor) -> torch.Tensor:
        """Binary image channels (B, C, H, W), any dtype → float, max-pooled by ``downsample``."""
        x = x.float()
        if self.cfg.downsample > 1:
            x = F.max_pool2d(x, self.cfg.downsample)
        return x

    def features(self, x: torch.Tensor, prev_action: torch.Tensor) -> torch.Tensor:
        """Preprocessed input (B, 4, H, W) and a_{t−1} (B,) → features (B, feature_dim)."""
        return torch.cat([self.encoder(x), one_hot_action(prev_action)], dim=1)

    def policy_logits(self, feat: torch.Tensor) -> torch.Tensor:
        return self.policy(feat)[0]  # (B, 10)

    def q_values(self, feat: torch.Tensor) -> torch.Tensor:
        return self.q(feat)  # (E, B, 10)


@dataclass
class ParamGroups:
    """Parameter split used by every algorithm's optimisers (paper: separate critic/actor/encoder lr)."""

    encoder: list[nn.Parameter] = field(default_factory=list)
    critic: list[nn.Parameter] = field(default_factory=list)
    actor: list[nn.Parameter] = field(default_factory=list)
    shift: list[nn.Parameter] = field(default_factory=list)


def param_groups(net: CasogNet) -> ParamGroups:
    g = ParamGroups()
    for name, p in net.named_parameters():
        if "shift_param" in name:
            g.shift.append(p)
        elif name.startswith("encoder."):
            g.encoder.append(p)
        elif name.startswith("q."):
            g.critic.append(p)
        elif name.startswith("policy."):
            g.actor.append(p)
        else:  # pragma: no cover - a new submodule must be assigned a group
            raise ValueError(f"parameter {name} has no optimiser group")
    return g
