"""Per-transition TD errors of a trained model (the platform's per-step heatmaps; paper Fig. "TD error
with different distal tip positions").

δ_TD = r + γ(1 − done)·V(o_{t+1}) − Q(o_t, a_t) with each algorithm's own V (CASOG: V^π of Eq. V with
the saved target Q̄; CQL: max Q̄; BCQ: Q̄ at the filtered argmax), networks in eval mode.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

from casog.data.transitions import Transitions
from casog.train.checkpoint import load_model_tensors
from casog.train.config import TrainConfig
from casog.train.data import DeviceData
from casog.train.runtime import resolve_device
from casog.train.trainer import TARGET_FILE, build_algorithm, load_transitions

log = logging.getLogger(__name__)


@torch.no_grad()
def td_errors(model_dir: str | os.PathLike, transitions: Transitions | str | os.PathLike, device: str = "auto",
              batch_size: int = 256, absolute: bool = True) -> np.ndarray:
    """TD error of every transition, (N,) float32 in the order of ``transitions`` (|δ| by default)."""
    model_dir = Path(model_dir)
    dev = resolve_device(device)
    tensors, d = load_model_tensors(model_dir, dev)
    cfg = TrainConfig.from_dict(d)
    algo = build_algorithm(cfg, dev)
    if not algo.has_q:
        raise ValueError(f"{cfg.algo} has no Q-function, so no TD error")
    algo.net.load_state_dict(tensors)
    if (model_dir / TARGET_FILE).exists():
        algo.target.load_state_dict(load_file(str(model_dir / TARGET_FILE), device=str(dev)))
    else:
        log.warning("%s: no %s, using Q for Q̄", model_dir, TARGET_FILE)
        algo.target.load_state_dict(algo.net.state_dict())
    t = load_transitions(transitions)
    if tuple(t.image_shape) != tuple(cfg.net.image_shape):
        raise ValueError(f"data image shape {t.image_shape} differs from the model's {cfg.net.image_shape}")
    data = DeviceData(t, dev, algo.net.cfg)
    out = torch.cat([algo.td_error(b) for b in data.batches(batch_size)])
    return (out.abs() if absolute else out).float().cpu().numpy()
