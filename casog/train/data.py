"""The dataset held on the training device, bit-packed, unpacked per batch with bit operations.

Only the packed frames and the per-transition index arrays live on the device. The frames are
max-pooled to the network's input size once, when the data is loaded (a max of binary masks is their
OR, so pooling then packing again loses nothing), not per batch. A batch gathers 4 packed rows per
observation — [vessel, wire_t, vessel, wire_{t−1}] for o_t and [vessel, wire_{t+1}, vessel, wire_t]
for o_{t+1}, and the target disc as a fifth with ``observation="target"`` — and unpacks them straight
into the network's compute dtype and memory format, so the encoder converts nothing. Nothing here
synchronises with the host.
"""

from __future__ import annotations

import sys

import numpy as np
import torch
import torch.nn.functional as F

from casog.algos.base import Batch
from casog.data.transitions import Transitions
from casog.nets import CasogNet, NetConfig


def unpack_bits(packed: torch.Tensor, n_bits: int) -> torch.Tensor:
    """Inverse of ``np.packbits`` (big bit order) on the device: (..., n_bytes) uint8 → (..., n_bits) uint8 {0,1}."""
    shifts = torch.arange(7, -1, -1, device=packed.device, dtype=torch.uint8)
    bits = (packed.unsqueeze(-1) >> shifts) & 1  # (..., n_bytes, 8)
    return bits.flatten(-2)[..., :n_bits]


def unpack_bits_channels_last(packed: torch.Tensor, n_bits: int) -> torch.Tensor:
    """``unpack_bits`` of (N, C, n_bytes) planes into (N, n_bits, C), channel innermost: the NHWC order a
    channels_last map keeps, so that nothing transposes the unpacked (C times larger) pixels; the bytes
    are transposed instead (1/8 of the pixels). With C = 4 on a little-endian machine the 4 bytes of a
    position are one int32 (plane c in byte c), and ``word >> (7 − j) & 0x01010101`` holds pixel j's 4
    channel bits in its 4 bytes: 8 int32 operations per 32 pixels instead of 32 uint8 ones."""
    n, c, n_bytes = packed.shape
    planes_last = packed.transpose(1, 2).contiguous()  # (N, n_bytes, C)
    if c == 4 and sys.byteorder == "little":
        shifts = torch.arange(7, -1, -1, device=packed.device, dtype=torch.int32)
        bits = ((planes_last.view(torch.int32) >> shifts) & 0x01010101).view(torch.uint8)  # (N, n_bytes, 32)
    else:
        shifts = torch.arange(7, -1, -1, device=packed.device, dtype=torch.uint8).view(8, 1)
        bits = (planes_last.unsqueeze(-2) >> shifts) & 1  # (N, n_bytes, 8, C)
    return bits.reshape(n, n_bytes * 8, c)[:, :n_bits]


def pack_bits(bits: torch.Tensor) -> torch.Tensor:
    """``np.packbits`` (big bit order, zero-padded) on the device: (..., n_bits) {0,1} → (..., ⌈n/8⌉) uint8."""
    n = bits.shape[-1]
    bits = F.pad(bits.to(torch.uint8), (0, (-n) % 8)).unflatten(-1, (-1, 8))
    shifts = torch.arange(7, -1, -1, device=bits.device, dtype=torch.uint8)
    return (bits << shifts).sum(-1, dtype=torch.uint8)


def pool_packed(packed: torch.Tensor, shape: tuple[int, int], k: int, chunk: int = 512) -> torch.Tensor:
    """Max-pool bit-packed (N, n_bytes) masks of ``shape`` by ``k`` → bit-packed (N, n_bytes') masks."""
    h, w = shape
    out = []
    for s in range(0, len(packed), chunk):
        img = unpack_bits(packed[s:s + chunk], h * w).view(-1, 1, h, w).float()
        out.append(pack_bits(F.max_pool2d(img, k).flatten(1)))
    return torch.cat(out) if out else packed.new_zeros((0, -(-(h // k) * (w // k) // 8)))


class DeviceData:
    """``Transitions`` on a device; ``batch(idx)`` builds the network inputs of rows ``idx`` in the
    format ``net`` (a ``NetConfig``: downsample, bf16, channels_last) computes in."""

    def __init__(self, t: Transitions, device: torch.device, net: NetConfig | None = None):
        net = net or NetConfig(image_shape=tuple(t.image_shape))
        self.device = device
        self.n = len(t)
        as_t = lambda a, dt: torch.as_tensor(np.ascontiguousarray(a), dtype=dt, device=device)  # noqa: E731
        k = net.downsample
        h, w = t.image_shape
        self.image_shape = (h // k, w // k)  # the network's input size
        frames, vessels = as_t(t.frames, torch.uint8), as_t(t.vessels, torch.uint8)
        if k > 1:
            frames, vessels = pool_packed(frames, (h, w), k), pool_packed(vessels, (h, w), k)
        self.frames = frames  # (F, n_bytes) at the input size
        self.vessels = vessels  # (P, n_bytes)
        self.channels = net.in_channels
        if net.observation == "target":
            if t.targets is None or t.goal is None:
                raise ValueError("observation='target' needs transitions with targets (Transitions.from_episodes)")
            targets = as_t(t.targets, torch.uint8)
            self.targets = pool_packed(targets, (h, w), k) if k > 1 else targets  # (G, n_bytes)
            self.goal = as_t(t.goal, torch.int64)
        self.dtype = torch.bfloat16 if net.bf16 else torch.float32
        self.memory_format = torch.channels_last if net.channels_last else torch.contiguous_format
        self.prev_frame = as_t(t.prev_frame, torch.int64)
        self.frame = as_t(t.frame, torch.int64)
        self.next_frame = as_t(t.next_frame, torch.int64)
        self.phantom = as_t(t.phantom, torch.int64)
        self.prev_action = as_t(t.prev_action, torch.int64)
        self.action = as_t(t.action, torch.int64)
        self.reward = as_t(t.reward, torch.float32)
        self.done = as_t(t.done, torch.bool)

    def __len__(self) -> int:
        return self.n

    def batch(self, idx: torch.Tensor) -> Batch:
        h, w = self.image_shape
        v = self.vessels[self.phantom[idx]]
        prev, cur, nxt = (self.frames[f[idx]] for f in (self.prev_frame, self.frame, self.next_frame))
        now, then = [v, cur, v, prev], [v, nxt, v, cur]  # o_t = [vessel, wire_t; vessel, wire_{t−1}], o_{t+1}
        if self.channels == 5:
            g = self.targets[self.goal[idx]]  # the episode's target, the same at t and t+1
            now.append(g)
            then.append(g)
        rows = torch.cat([torch.stack(now, 1), torch.stack(then, 1)])
        c = self.channels
        if self.memory_format == torch.channels_last:
            nhwc = unpack_bits_channels_last(rows, h * w).view(-1, h, w, c)
            obs = nhwc.to(self.dtype, memory_format=torch.contiguous_format).permute(0, 3, 1, 2)
        else:
            obs = unpack_bits(rows, h * w).view(-1, c, h, w).to(self.dtype)
        return Batch(obs=obs, prev_action=self.prev_action[idx], action=self.action[idx],
                     reward=self.reward[idx], done=self.done[idx], idx=idx)

    def batches(self, batch_size: int):
        """All transitions in order, in batches (for the TD error over the dataset)."""
        for start in range(0, self.n, batch_size):
            yield self.batch(torch.arange(start, min(start + batch_size, self.n), device=self.device))


class FeatureTable:
    """The features of every transition of a ``DeviceData`` under a frozen encoder, computed once:
    o_t with a_{t−1} and o_{t+1} with a_t. ``batch(idx)`` gathers rows of it into a ``Batch`` that
    carries ``feat`` and no images; ``batches`` as ``DeviceData``'s. Valid only while the encoder's
    weights stay as they were and nothing random runs in it (``Algorithm.caches_rl_features``)."""

    MAX_BYTES = 4 << 30  # refuse (the caller runs the encoder per step instead) above this

    def __init__(self, data: DeviceData, net: CasogNet, batch_size: int = 256):
        if not self.fits(len(data), net.cfg):
            raise ValueError(f"a feature table of {len(data)} transitions would exceed {self.MAX_BYTES} bytes")
        self.data, self.device, self.n = data, data.device, len(data)
        now, nxt = [], []
        was = net.training
        net.eval()  # the same forward as in training: without A-LIX the encoder has no train mode
        with torch.no_grad():
            for b in data.batches(batch_size):
                f = net.features(b.obs, b.input_actions)
                now.append(f[: len(b)])
                nxt.append(f[len(b):])
        net.train(was)
        self.now, self.next = torch.cat(now), torch.cat(nxt)  # (N, F) each

    @staticmethod
    def fits(n: int, cfg: NetConfig) -> bool:
        return 2 * n * cfg.feature_dim * (2 if cfg.bf16 else 4) <= FeatureTable.MAX_BYTES

    def __len__(self) -> int:
        return self.n

    def batch(self, idx: torch.Tensor) -> Batch:
        d = self.data
        return Batch(obs=None, feat=torch.cat([self.now[idx], self.next[idx]]),
                     prev_action=d.prev_action[idx], action=d.action[idx],
                     reward=d.reward[idx], done=d.done[idx], idx=idx)

    batches = DeviceData.batches  # all transitions in order, in batches, as DeviceData's
