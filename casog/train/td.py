"""Per-transition TD errors of a trained model and what its policy would have done (the platform's
per-step heatmaps and its model-vs-human review; paper Fig. "TD error with different distal tip positions").

δ_TD = r + γ(1 − done)·V(o_{t+1}) − Q(o_t, a_t) with each algorithm's own V (CASOG: V^π of Eq. V with
the saved target Q̄; CQL: max Q̄; BCQ: Q̄ at the filtered argmax), networks in eval mode.

In the same pass over the same batches: π(·|o_t), the deployed policy's distribution over the 10 actions
at o_t (``Algorithm.action_probs``, exactly what ``casog.train.policy.Policy`` serves: π for CASOG and BC,
softmax(Q) for CQL, softmax(Q) over the filtered actions for BCQ), and its greedy action argmax π.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

from casog.algos.base import Algorithm
from casog.data.transitions import Transitions
from casog.train.checkpoint import load_model_tensors
from casog.train.config import TrainConfig
from casog.train.data import DeviceData
from casog.train.runtime import resolve_device
from casog.train.trainer import TARGET_FILE, build_algorithm, load_transitions

log = logging.getLogger(__name__)

PROB_DECIMALS = 6
"""π is written with 6 decimals (the review shows 3; the greedy action is taken before rounding)."""


@dataclass(frozen=True)
class TDPolicy:
    """A model's view of every transition, in the order of the transitions it was computed on."""

    td: np.ndarray | None  # (N,) float32 δ_TD (|δ_TD| by default); None: the algorithm has no Q (BC)
    probs: np.ndarray  # (N, 10) float32 π(·|o_t), rows sum to 1
    greedy: np.ndarray  # (N,) int64 argmax_a π(a|o_t)


def load_algorithm(model_dir: Path, dev: torch.device) -> Algorithm:
    """A saved model folder as its Algorithm: the online net, Q̄ where saved, networks in eval mode."""
    tensors, d = load_model_tensors(model_dir, dev)
    algo = build_algorithm(TrainConfig.from_dict(d), dev)
    algo.net.load_state_dict(tensors)
    if (model_dir / TARGET_FILE).exists():
        algo.target.load_state_dict(load_file(str(model_dir / TARGET_FILE), device=str(dev)))
    else:
        if algo.has_q:
            log.warning("%s: no %s, using Q for Q̄", model_dir, TARGET_FILE)
        algo.target.load_state_dict(algo.net.state_dict())
    algo.net.eval()  # no A-LIX shift, as served
    return algo


@torch.no_grad()
def td_and_policy(model_dir: str | os.PathLike, transitions: Transitions | str | os.PathLike, device: str = "auto",
                  batch_size: int = 256, absolute: bool = True, need_td: bool = False) -> TDPolicy:
    """TD errors (where the algorithm has a Q; ``need_td`` makes their absence an error) and π with its
    greedy action for every transition, from one load of the model and one pass over the data."""
    model_dir = Path(model_dir)
    dev = resolve_device(device)
    algo = load_algorithm(model_dir, dev)
    cfg = algo.cfg
    if need_td and not algo.has_q:
        raise ValueError(f"{cfg.algo} has no Q-function, so no TD error")
    t = load_transitions(transitions)
    if tuple(t.image_shape) != tuple(cfg.net.image_shape):
        raise ValueError(f"data image shape {t.image_shape} differs from the model's {cfg.net.image_shape}")
    data = DeviceData(t, dev, algo.net.cfg)
    tds, probs = [], []
    for b in data.batches(batch_size):
        if algo.has_q:
            tds.append(algo.td_error(b))
        feat = algo.net.features(b.x, b.prev_action)  # o_t rows only: π is asked where a_t was taken
        probs.append(type(algo).action_probs(algo.net, feat, cfg).float())  # (B, 10)
    p = torch.cat(probs) if probs else torch.zeros((0, 10))
    td = None
    if algo.has_q:
        out = torch.cat(tds) if tds else torch.zeros(0)
        td = (out.abs() if absolute else out).float().cpu().numpy()
    return TDPolicy(td=td, probs=p.cpu().numpy(), greedy=p.argmax(-1).cpu().numpy().astype(np.int64))


def td_errors(model_dir: str | os.PathLike, transitions: Transitions | str | os.PathLike, device: str = "auto",
              batch_size: int = 256, absolute: bool = True) -> np.ndarray:
    """TD error of every transition, (N,) float32 in the order of ``transitions`` (|δ| by default)."""
    return td_and_policy(model_dir, transitions, device, batch_size, absolute, need_td=True).td


def episode_report(model_dir: str | os.PathLike, data_dir: str | os.PathLike, device: str = "auto") -> dict:
    """What the service stores for a dataset folder, keyed by episode file name, steps in order::

        {"episodes": {"<file>.npz": [|δ_0|, ...]},                 # absent for a model without Q (BC)
         "policy": {"<file>.npz": {"greedy": [a_0, ...], "probs": [[π_0(0), ..., π_0(9)], ...]}}}

    (``episodes`` keeps the name and shape it had before π was added, so older readers still read it.)"""
    from casog.data import load_dataset

    ds = load_dataset(data_dir)
    t = load_transitions(ds)
    r = td_and_policy(model_dir, t, device=device)
    td_out: dict[str, list[float]] = {}
    pi_out: dict[str, dict[str, list]] = {}
    for i, path in enumerate(ds.paths):
        sel = np.flatnonzero(t.episode == i)
        sel = sel[np.argsort(t.step[sel])]
        if r.td is not None:
            td_out[path.name] = [float(v) for v in r.td[sel]]
        pi_out[path.name] = {"greedy": [int(a) for a in r.greedy[sel]],
                             "probs": np.round(r.probs[sel].astype(np.float64), PROB_DECIMALS).tolist()}
    return {**({"episodes": td_out} if r.td is not None else {}), "policy": pi_out}
