"""The dataset held on the training device, bit-packed, unpacked per batch with bit operations.

Only the packed frames (ceil(H·W/8) bytes each) and the per-transition index arrays live on the
device; a batch gathers 4 packed rows per transition (vessel, o_{t−1}, o_t, o_{t+1} wire masks),
unpacks them with shifts and masks on uint8 tensors, and max-pools them to the network's input size.
Nothing here synchronises with the host.
"""

from __future__ import annotations

import numpy as np
import torch

from casog.algos.base import Batch
from casog.data.transitions import Transitions


def unpack_bits(packed: torch.Tensor, n_bits: int) -> torch.Tensor:
    """Inverse of ``np.packbits`` (big bit order) on the device: (..., n_bytes) uint8 → (..., n_bits) uint8 {0,1}."""
    shifts = torch.arange(7, -1, -1, device=packed.device, dtype=torch.uint8)
    bits = (packed.unsqueeze(-1) >> shifts) & 1  # (..., n_bytes, 8)
    return bits.flatten(-2)[..., :n_bits]


class DeviceData:
    """``Transitions`` on a device; ``batch(idx)`` builds the network inputs of rows ``idx``."""

    def __init__(self, t: Transitions, device: torch.device, prepare=None):
        self.device = device
        self.image_shape = tuple(t.image_shape)
        self.n = len(t)
        as_t = lambda a, dt: torch.as_tensor(np.ascontiguousarray(a), dtype=dt, device=device)  # noqa: E731
        self.frames = as_t(t.frames, torch.uint8)  # (F, n_bytes)
        self.vessels = as_t(t.vessels, torch.uint8)  # (P, n_bytes)
        self.prev_frame = as_t(t.prev_frame, torch.int64)
        self.frame = as_t(t.frame, torch.int64)
        self.next_frame = as_t(t.next_frame, torch.int64)
        self.phantom = as_t(t.phantom, torch.int64)
        self.prev_action = as_t(t.prev_action, torch.int64)
        self.action = as_t(t.action, torch.int64)
        self.reward = as_t(t.reward, torch.float32)
        self.done = as_t(t.done, torch.bool)
        # ``prepare`` (the network's float conversion + max-pool) runs on the unpacked masks.
        self.prepare = prepare or (lambda x: x.float())

    def __len__(self) -> int:
        return self.n

    def batch(self, idx: torch.Tensor) -> Batch:
        h, w = self.image_shape
        rows = torch.stack([self.vessels[self.phantom[idx]], self.frames[self.prev_frame[idx]],
                            self.frames[self.frame[idx]], self.frames[self.next_frame[idx]]], 1)  # (B, 4, n_bytes)
        img = self.prepare(unpack_bits(rows, h * w).view(-1, 4, h, w))  # (B, 4, H', W'): v, w_{t−1}, w_t, w_{t+1}
        v, prev, cur, nxt = img.unbind(1)
        x = torch.stack([v, cur, v, prev], 1)  # [o_t; o_{t−1}]
        next_x = torch.stack([v, nxt, v, cur], 1)  # [o_{t+1}; o_t]
        return Batch(x=x, prev_action=self.prev_action[idx], action=self.action[idx], reward=self.reward[idx],
                     done=self.done[idx], next_x=next_x, idx=idx)

    def batches(self, batch_size: int):
        """All transitions in order, in batches (for the TD error over the dataset)."""
        for start in range(0, self.n, batch_size):
            yield self.batch(torch.arange(start, min(start + batch_size, self.n), device=self.device))
