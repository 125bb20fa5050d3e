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
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from casog.kernels import fused_shift, fused_shift_applies
from casog.netconfig import NetConfig
from casog.sim.actions import N_ACTION_TOKENS, N_ACTIONS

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

    def forward(self, z: torch.Tensor, measure: bool = False, shift: torch.Tensor | None = None,
                relu: bool = False) -> torch.Tensor:
        """ẑ = shift(z); with ``relu``, z is a pre-activation and ẑ = shift(ReLU(z)) (one fused pass on
        CPU). The ND is always that of ∂L/∂ẑ."""
        if not self.training:
            return F.relu(z) if relu else z
        if shift is None:
            shift = self.sample_shift(z.device)
        out = shift_bilinear(z, shift, self.shift_max, relu=relu)
        if measure and out.requires_grad:
            out.register_hook(self._capture_nd)
        return out

    def _capture_nd(self, grad: torch.Tensor) -> None:
        self.nd = normalized_discontinuity(grad.detach(), self.nd_denominator)

    def extra_repr(self) -> str:
        return f"shift_max={self.shift_max}, nd_denominator={self.nd_denominator!r}"


def shift_bilinear(z: torch.Tensor, shift: torch.Tensor, max_shift: float = 2.5, relu: bool = False) -> torch.Tensor:
    """ẑ(c, h, w) = bilinear z(c, h + δ_h, w + δ_w), replicate border; (B, C, H, W) → same dtype and
    memory format; with ``relu``, of ReLU(z). CPU maps go to the fused kernel of ``casog/kernels`` (a
    custom operator, so ``torch.compile`` calls it too; one pass each way, ReLU and its derivative
    included, f kept in float32), everything else to :func:`shift_separable` after ``F.relu``, the
    reference it is tested against (CUDA, whose gathers are fast; ``CASOG_ALIX_KERNEL=torch``)."""
    if fused_shift_applies(z):
        return fused_shift(z, shift, relu)
    return shift_separable(F.relu(z) if relu else z, shift, max_shift)


def shift_separable(z: torch.Tensor, shift: torch.Tensor, max_shift: float = 2.5) -> torch.Tensor:
    """The reference of :func:`shift_bilinear` (and its CUDA path). ``shift`` = (δ_h, δ_w), one offset
    for the whole batch, |δ| ≤ ``max_shift``.

    Bilinear weights are separable, so the four-term formula is two one-axis lerps: along H,
    ẑ[h] = (1 − f)·z[clamp(h + k)] + f·z[clamp(h + k + 1)] with k = ⌊δ_h⌋, f = δ_h − k, then the same
    along W (clamping the index to the map is the replicate border). No ``grid_sample``, no padded
    copy, no scatter in the backward (``_AxisShift``), and the indices are built on the device from
    the shift tensor, so nothing synchronises with the host. The integer part is exact; only f is
    rounded to z's dtype (bf16: ≤ 0.002 px).
    """
    if z.dim() == 4 and not z.is_contiguous() and z.is_contiguous(memory_format=torch.channels_last):
        # Work on the NHWC view so that every gather copies contiguous rows of W·C values.
        nhwc = z.permute(0, 2, 3, 1)
        out = _AxisShift.apply(_AxisShift.apply(nhwc, shift[0], 1, max_shift), shift[1], 2, max_shift)
        return out.permute(0, 3, 1, 2)
    d = z.dim()
    return _AxisShift.apply(_AxisShift.apply(z, shift[0], d - 2, max_shift), shift[1], d - 1, max_shift)


class _AxisShift(torch.autograd.Function):
    """z shifted by δ (a 0-dim tensor, pixels; no gradient) along ``dim``, linear interpolation,
    clamped border: out[i] = (1 − f)·z[c(i + k)] + f·z[c(i + k + 1)], c = clamp to [0, n − 1].

    Forward: one gather of the n + 1 rows z[c(i + k)], i = 0..n, and a lerp of neighbouring rows.
    Backward, the adjoint, also without a scatter: an interior row j receives
    (1 − f)·g[j − k] + f·g[j − k − 1] (g read as 0 outside 0..n − 1) — one gather from the
    zero-padded g and one lerp — and the border rows 0 and n − 1 sum every output the clamp sent
    to them, which lie within ⌈max_shift⌉ + 2 rows of the border.
    """

    @staticmethod
    def forward(ctx, z, delta, dim, max_shift):
        n = z.shape[dim]
        floor = torch.floor(delta.detach())
        k = floor.to(torch.int64)
        f = (delta.detach() - floor).to(z.dtype)
        rows = z.index_select(dim, (torch.arange(n + 1, device=z.device) + k).clamp(0, n - 1))
        ctx.save_for_backward(k, f)
        ctx.dim, ctx.n, ctx.window = dim, n, min(n, math.ceil(max_shift) + 2)
        return torch.lerp(rows.narrow(dim, 0, n), rows.narrow(dim, 1, n), f)

    @staticmethod
    def backward(ctx, g):
        k, f = ctx.saved_tensors
        dim, n, m = ctx.dim, ctx.n, ctx.window
        if n == 1:  # every output reads row 0
            return g.sum(dim, keepdim=True), None, None, None
        pad = [0, 0] * (g.dim() - 1 - dim)
        gp = F.pad(g, [*pad, 1, 1])  # gp[r] = g[r − 1], zero rows at g[−1] and g[n]
        # q[r] = g[r − k − 1], r = 0..n (0 outside), so row j gets lerp(q[j + 1], q[j], f).
        q = gp.index_select(dim, (torch.arange(n + 1, device=g.device) - k).clamp(0, n + 1))
        gz = torch.lerp(q.narrow(dim, 1, n), q.narrow(dim, 0, n), f)
        # Border rows: the gather's source rows i (0..n) clamped onto row 0 (i + k ≤ 0) or row n − 1
        # (i + k ≥ n − 1) pass on ∂/∂rows[i] = (1 − f)·g[i] + f·g[i − 1].
        shape = [1] * g.dim()
        shape[dim] = m + 1
        i = torch.arange(m + 1, device=g.device)
        head = torch.lerp(gp.narrow(dim, 1, m + 1), gp.narrow(dim, 0, m + 1), f)  # i = 0..m
        tail = torch.lerp(gp.narrow(dim, n - m + 1, m + 1), gp.narrow(dim, n - m, m + 1), f)  # i = n − m..n
        gz.narrow(dim, 0, 1).copy_((head * (i + k <= 0).view(shape).to(g.dtype)).sum(dim, keepdim=True))
        gz.narrow(dim, n - 1, 1).copy_((tail * (i + n - m + k >= n - 1).view(shape).to(g.dtype)).sum(dim, keepdim=True))
        return gz, None, None, None


# ---------------------------------------------------------------------------------------------
# Encoder and heads
# ---------------------------------------------------------------------------------------------


class Encoder(nn.Module):
    """(o_t, o_{t−1}) as 4 binary channels (5 with the target: ``cfg.observation``) → flattened conv
    features (B, C·H′·W′) in ``dtype``."""

    def __init__(self, cfg: NetConfig):
        super().__init__()
        self.cfg = cfg
        chans = (cfg.in_channels, *cfg.channels)
        self.convs = nn.ModuleList(nn.Conv2d(chans[i], chans[i + 1], cfg.kernel, stride=cfg.strides[i])
                                   for i in range(len(cfg.channels)))
        self.alix = ALIX(cfg.shift_init, cfg.shift_max, cfg.nd_denominator) if cfg.alix else None

    @property
    def dtype(self) -> torch.dtype:
        """The dtype of the conv activations and of the features: bf16 when ``cfg.bf16``."""
        return torch.bfloat16 if self.cfg.bf16 else torch.float32

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # x: (B, 4 or 5, H, W) in {0, 1}. Training batches arrive already in the compute dtype and memory
        # format (casog/train/data.py), so these conversions are no-ops there.
        if x.dtype != torch.float64:
            x = x.to(self.dtype)
        if self.cfg.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        # Under autocast only the conv weights are cast (once per forward: 28k parameters); the
        # activations stay bf16 from layer to layer, A-LIX included.
        with torch.autocast(x.device.type, dtype=torch.bfloat16, enabled=self.cfg.bf16):
            last = len(self.convs) - 1
            for i, conv in enumerate(self.convs):
                x = conv(x)
                x = F.relu(x) if self.alix is None else self.alix(x, measure=i == last, relu=True)
        return x.flatten(1)  # logical (C, H, W) order whatever the memory format


class EnsembleMLP(nn.Module):
    """E independent MLPs evaluated as one: weights (E, in, out), so twin critics are one module.

    (B, in) or (E, B, in) → (E, B, out). Each member is initialised like ``nn.Linear``. With
    ``bf16_hidden`` the hidden layers multiply in bf16 (float32 accumulation; the first layer is
    most of a step's FLOPs at 140×140), and the output layer — the values the losses read — always
    in float32.
    """

    def __init__(self, in_dim: int, hidden: int, hidden_layers: int, out_dim: int, ensemble: int = 1,
                 bf16_hidden: bool = False):
        super().__init__()
        dims = [in_dim] + [hidden] * hidden_layers + [out_dim]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for d_in, d_out in zip(dims[:-1], dims[1:], strict=True):
            bound = 1 / math.sqrt(d_in)
            self.weights.append(nn.Parameter(torch.empty(ensemble, d_in, d_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(ensemble, 1, d_out).uniform_(-bound, bound)))
        self.ensemble = ensemble
        self.bf16_hidden = bf16_hidden

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n = len(self.weights)
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            if x.dtype == torch.float64:
                dt = torch.float64
            else:
                dt = torch.bfloat16 if self.bf16_hidden and i < n - 1 else torch.float32
            x, b = x.to(dt), b.to(dt)
            if x.dim() == 2:
                # A shared input (B, in): all members in one GEMM, x @ [W_1 | ... | W_E] — one large
                # matmul instead of E small ones, and no copy of x per member. The cast and the
                # [W_1 | ... | W_E] layout are one copy (and one in the backward), not two.
                e, d_in, d_out = w.shape
                w_cat = w.permute(1, 0, 2).to(dt, memory_format=torch.contiguous_format).reshape(d_in, e * d_out)
                x = (x @ w_cat).view(-1, e, d_out).transpose(0, 1) + b
            else:
                x = torch.baddbmm(b, x, w.to(dt))  # (E, B, in) @ (E, in, out)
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
        self.policy = EnsembleMLP(cfg.feature_dim, cfg.hidden, cfg.hidden_layers, N_ACTIONS, 1, cfg.bf16)
        self.q = EnsembleMLP(cfg.feature_dim, cfg.hidden, cfg.hidden_layers, N_ACTIONS, cfg.n_critics, cfg.bf16)

    @property
    def alix(self) -> ALIX | None:
        return self.encoder.alix

    def preprocess(self, obs: torch.Tensor, prev_obs: torch.Tensor) -> torch.Tensor:
        """Two (B, 2, H, W) binary observations (any dtype) → (B, 4, H/k, W/k) float network input; with
        the target, (B, 3, H, W) each → (B, 5, H/k, W/k): [vessel, wire_t, vessel, wire_{t−1}, target_t]."""
        return self.prepare(torch.cat([obs[:, :2], prev_obs[:, :2], obs[:, 2:]], dim=1))

    def prepare(self, x: torch.Tensor) -> torch.Tensor:
        """Binary image channels (B, C, H, W), any dtype → float, max-pooled by ``downsample``."""
        x = x.float()
        if self.cfg.downsample > 1:
            x = F.max_pool2d(x, self.cfg.downsample)
        return x

    def features(self, x: torch.Tensor, prev_action: torch.Tensor) -> torch.Tensor:
        """Preprocessed input (B, 4, H, W) and a_{t−1} (B,) → features (B, feature_dim), in the
        encoder's dtype (bf16 with ``cfg.bf16``: the heads' hidden layers take them as they are)."""
        z = self.encoder(x)
        return torch.cat([z, one_hot_action(prev_action).to(z.dtype)], dim=1)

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
