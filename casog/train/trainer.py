"""The one trainer for CASOG, its ablations, BC, BCQ and CQL.

* device: CUDA when present (``device="auto"``), else CPU; the dataset lives there bit-packed;
* no host synchronisation per step: loss values accumulate as device tensors and are read every
  ``log_every`` steps; sampling and transition-weight updates stay on the device;
* every ``eval_every`` steps: mean |δ_TD| over *all* training transitions (unweighted, in eval mode —
  the paper's "TD error during training") and over the held-out episodes if any; BC: validation NLL,
  keeping the best model;
* offline RL with a frozen encoder (and no A-LIX) trains both heads on the encoder's features of every
  transition, computed once at the phase change (``FeatureTable``): no convolution per step; so do
  pretraining's J(Q) steps when they follow imitation (``pretrain_critic="after"``);
* every ``curve_every`` steps (and at the end of imitation and of the run): the learning curve, the
  current policy delivering in the simulator (casog/train/curve.py), without touching the training's
  random stream;
* every ``checkpoint_every`` steps: a resumable checkpoint, and the RNG is re-seeded from
  (seed, step) so that a resumed run draws the same batches and shifts as an uninterrupted one. A
  checkpoint holds both networks, α, S, every optimiser's state, the sampler's transition weights,
  the RNG states (for a stop between checkpoint boundaries: ``stop_at``), the running sums of the
  metrics line in progress and the learning curve so far: a run resumed from it computes the same
  values as one left uninterrupted (tests/test_resume.py).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from casog.algos import ALGORITHMS, Algorithm, loss_dict
from casog.data.transitions import Transitions
from casog.train import checkpoint as ck
from casog.train.config import TrainConfig
from casog.train.curve import curve_due, curve_points
from casog.train.data import DeviceData, FeatureTable
from casog.train.per import TransitionSampler
from casog.train.runtime import (
    keep_freed_memory,
    load_rng_state,
    resolve_device,
    resolve_precision,
    rng_state,
)

log = logging.getLogger(__name__)

METRICS_FILE = "metrics.jsonl"
TARGET_FILE = "target.safetensors"
TENSORBOARD_DIR = "tensorboard"
PRETRAINED_DIR = "pretrained"
"""A run's end-of-imitation network, as a model folder (model.safetensors + config.json), written when
imitation pretraining ends and offline RL (or pretraining's critic steps) follows."""


@dataclass
class TrainResult:
    out: Path
    step: int
    metrics: list[dict]  # the lines written to metrics.jsonl by this call


def step_seed(seed: int, step: int) -> int:
    """A 63-bit seed derived from (seed, step), independent across steps."""
    return int.from_bytes(hashlib.sha256(f"casog:{seed}:{step}".encode()).digest()[:8], "little") >> 1


def load_transitions(data: Any, successful_only: bool = False) -> Transitions:
    """A dataset folder, a ``casog.data.Dataset`` or ``Transitions`` → ``Transitions``.

    ``successful_only`` keeps only episodes with outcome "success"; it needs episode metadata, so a
    bare ``Transitions`` must carry an ``episode_success`` (n_episodes,) bool array for it.
    """
    if isinstance(data, (str, os.PathLike)):
        from casog.data import load_dataset

        data = load_dataset(data)
    if isinstance(data, Transitions):
        if successful_only:
            ok = getattr(data, "episode_success", None)
            if ok is None:
                raise ValueError("successful_only needs episode outcomes: pass a dataset folder or Dataset, "
                                 "or set Transitions.episode_success")
            data = data.select_episodes(np.flatnonzero(np.asarray(ok)))
        return data
    episodes = [e for e in data.episodes if e.success] if successful_only else list(data.episodes)
    if not episodes:
        raise ValueError("no episodes to train on" + (" (none successful)" if successful_only else ""))
    return Transitions.from_episodes(episodes, data.phantoms)


def split_episodes(t: Transitions, valid_fraction: float, seed: int) -> tuple[Transitions, Transitions | None]:
    """Hold out ``valid_fraction`` of the episodes (``Transitions.split``); 0 → (t, None)."""
    if valid_fraction <= 0:
        return t, None
    return t.split(valid_fraction, seed)


def build_algorithm(cfg: TrainConfig, device: torch.device) -> Algorithm:
    return ALGORITHMS[cfg.family](cfg, cfg.net, device)


class _Running:
    """Sums of logged scalars as device tensors; one host read per ``flush``."""

    def __init__(self) -> None:
        self.sums: dict[str, torch.Tensor] = {}
        self.count = 0

    def add(self, values: dict[str, torch.Tensor]) -> None:
        for k, v in values.items():
            self.sums[k] = self.sums[k] + v if k in self.sums else v.clone()
        self.count += 1

    def state(self) -> tuple[dict[str, torch.Tensor], int]:
        """(sums, count) of the line in progress, for a checkpoint taken between log lines."""
        return {f"running.{k}": v for k, v in self.sums.items()}, self.count

    def load(self, tensors: dict[str, torch.Tensor], count: int) -> None:
        self.sums = {k[len("running."):]: v.clone() for k, v in tensors.items() if k.startswith("running.")}
        self.count = count

    def flush(self) -> dict[str, float]:
        if not self.count:
            return {}
        keys = list(self.sums)
        means = (torch.stack([self.sums[k] for k in keys]) / self.count).tolist()  # the one sync
        self.sums, self.count = {}, 0
        return dict(zip(keys, means, strict=True))


@torch.no_grad()
def mean_abs_td(algo: Algorithm, data: DeviceData | FeatureTable, batch_size: int) -> float:
    """Unweighted mean |δ_TD| over every transition of ``data`` (eval mode: no A-LIX shift)."""
    total = torch.zeros((), device=data.device)
    for b in data.batches(batch_size):
        total += algo.td_error(b).abs().sum()
    return float(total) / max(len(data), 1)


def rl_data(algo: Algorithm, data: DeviceData | None, batch_size: int) -> DeviceData | FeatureTable | None:
    """What the offline-RL loop trains on: the frozen encoder's features of ``data`` (FeatureTable),
    with Q̄'s encoder set to the encoder, where the algorithm allows it and the table fits; else
    ``data`` itself (the encoder runs at every step)."""
    if data is None or not algo.caches_rl_features or not FeatureTable.fits(len(data), algo.net.cfg):
        return data
    algo.freeze_target_encoder()
    return FeatureTable(data, algo.net, batch_size)


def train(cfg: TrainConfig, data: Any, out: str | os.PathLike, resume: bool = False, progress: bool = True,
          stop_at: int | None = None, callback: Callable[[int, dict], None] | None = None) -> TrainResult:
    """Train ``cfg.algo`` on ``data`` (folder, Dataset or Transitions) into the run folder ``out``.

    Writes ``out/config.json``, ``out/model.safetensors`` (online net; BC: best validation model),
    ``out/target.safetensors`` (Q̄, for TD errors), ``out/metrics.jsonl``, ``out/checkpoint/`` and, where
    offline RL follows imitation, ``out/pretrained/`` (the end-of-imitation network, a model folder).
    ``resume`` continues from ``out/checkpoint`` (with the config saved there). ``stop_at`` ends the
    call after that many total steps (a checkpoint is written), as a preemption would. ``callback``
    gets (step, metrics line) at every log line — the service's progress/heartbeat hook.
    With ``cfg.curve_every`` the learning curve's lines ("kind": "curve", casog/train/curve.py) are
    written too, evaluated on the dataset's first phantom (a bare ``Transitions``: the default one).
    """
    out = Path(out)
    cfg.validate()
    cfg = resolve_precision(cfg, resolve_device(cfg.device))
    saved = load_saved_config(out) if resume else None
    if saved is not None:
        if saved.to_dict() != dataclasses.replace(cfg, net=dataclasses.replace(
                cfg.net, image_shape=saved.net.image_shape)).to_dict():
            log.warning("resume: using the config saved in %s, not the one given", out)
        cfg = saved
    device = resolve_device(cfg.device)
    if device.type == "cpu":
        keep_freed_memory()
        if cfg.threads:
            torch.set_num_threads(cfg.threads)

    if isinstance(data, (str, os.PathLike)):
        from casog.data import load_dataset

        data = load_dataset(data)
    phantoms = getattr(data, "phantoms", None)
    phantom = next(iter(phantoms.values())) if phantoms else None  # where the learning curve delivers
    transitions = load_transitions(data, cfg.successful_only)
    train_t, valid_t = split_episodes(transitions, cfg.valid_fraction, cfg.split_seed)
    cfg = dataclasses.replace(cfg, net=dataclasses.replace(cfg.net, image_shape=tuple(transitions.image_shape)))

    torch.manual_seed(cfg.seed)
    algo = build_algorithm(cfg, device)
    algo.train_mode()
    train_data = DeviceData(train_t, device, algo.net.cfg)
    valid_data = DeviceData(valid_t, device, algo.net.cfg) if valid_t is not None and len(valid_t) else None
    sampler = TransitionSampler(len(train_data), device, prioritised=cfg.per and algo.uses_transition_weights,
                                eps1=cfg.per_eps1, eps2=cfg.per_eps2, tau=cfg.per_tau, k=cfg.per_k)

    start, best = 0, float("inf")
    running = _Running()
    curve: list[dict] = []  # the learning curve's lines so far (a checkpoint keeps them)
    state = ck.load_checkpoint(out, device) if resume else None
    if state is not None:
        meta, tensors, optim = state
        algo.load_state_tensors({k: v for k, v in tensors.items() if not k.startswith(_TRAINER_STATE)})
        sampler.weights = tensors["sampler.weights"].clone()
        for name, opt in algo.optimizers.items():
            ck.load_optimizer(name, opt, optim, meta["optimizers"][name])
        start = int(meta["step"])
        best = float(meta["best_valid"]) if meta.get("best_valid") is not None else float("inf")
        load_rng_state(tensors, device)
        running.load(tensors, int(meta.get("running_count", 0)))
        curve = list(meta.get("curve", []))
    out.mkdir(parents=True, exist_ok=True)
    (out / ck.CONFIG_FILE).write_text(json.dumps({"format": ck.FORMAT, **cfg.to_dict()}, indent=2))
    metrics_path = out / METRICS_FILE
    _truncate_metrics(metrics_path, start)

    written: list[dict] = []
    tb = open_tensorboard(out, start) if cfg.tensorboard else None

    def emit(line: dict) -> None:
        written.append(line)
        with metrics_path.open("a") as f:
            f.write(json.dumps(line) + "\n")
        if tb is not None:
            write_scalars(tb, line)
        if callback is not None:
            callback(line["step"], line)

    total = cfg.total_steps
    end = min(total, stop_at) if stop_at is not None else total
    bar = tqdm(total=total, initial=start, disable=not progress, desc=cfg.algo, unit="step")
    # The offline-RL loop of a frozen encoder trains on its features, computed once (FeatureTable).
    train_src, valid_src, in_rl = train_data, valid_data, False
    for step in range(start, end):
        if step % cfg.checkpoint_every == 0:
            torch.manual_seed(step_seed(cfg.seed, step))
        phase = cfg.phase(step)
        if phase != "pretrain" and not in_rl:  # "critic" (pretrain_critic="after") or "rl"
            in_rl = True
            train_src, valid_src = (rl_data(algo, d, cfg.eval_batch) for d in (train_data, valid_data))
        idx = sampler.sample(cfg.batch_size)
        loss, td_rows = algo.update(train_src.batch(idx), phase)
        if td_rows is not None:
            sampler.update(idx, td_rows)
        running.add(loss_dict(loss))
        s = step + 1
        bar.update(1)
        if s % cfg.log_every == 0 or s == total or cfg.phase(s) != phase:
            line = {"step": s, "phase": phase, "kind": "train", **running.flush()}
            emit(line)
            bar.set_postfix({k: f"{v:.3g}" for k, v in line.items() if k in ("critic", "imitation", "actor")})
        if curve_due(cfg, s):  # before the eval line, so that a run's last line stays its "eval"
            for point in curve_points(algo.net, cfg, s, phase, phantom, device):
                curve.append(point)
                emit(point)
        if s % cfg.eval_every == 0 or s == total:
            line = {"step": s, "phase": phase, "kind": "eval"}
            if algo.has_q:
                line["td_train"] = mean_abs_td(algo, train_src, cfg.eval_batch)
                # the largest ‖W‖_F of the Q head: whether ATAC's l2 bound (q_l2_bound) ever binds
                line["q_weight_norm"] = max(float(w.detach().flatten(1).norm(dim=1).max()) for w in algo.net.q.weights)
                if valid_src is not None:
                    line["td_valid"] = mean_abs_td(algo, valid_src, cfg.eval_batch)
            if cfg.family == "bc" and valid_data is not None:
                nll = sum(float(algo.validation_nll(b)) for b in valid_data.batches(cfg.eval_batch))
                line["valid_nll"] = nll / len(valid_data)
                if line["valid_nll"] < best:
                    best = line["valid_nll"]
                    ck.save_model(out, algo.net, cfg.to_dict())
                line["best_valid_nll"] = best
            if cfg.net.alix and algo.net.alix is not None:
                line["shift"] = float(algo.net.alix.shift_range.detach())
            if sampler.prioritised:
                w = sampler.weights
                line["weight_mean"], line["weight_max"] = float(w.mean()), float(w.max())
            emit(line)
        if s == cfg.pretrain_steps and s < total and cfg.family != "bc":
            # the run's own end-of-imitation policy, kept as a model folder (casog eval RUN/pretrained)
            ck.save_model(out / PRETRAINED_DIR, algo.net, cfg.to_dict())
        if s % cfg.checkpoint_every == 0 or s == end:
            _save(out, cfg, algo, sampler, s, best, running, curve)
    bar.close()
    if tb is not None:
        tb.close()
    return TrainResult(out=out, step=end, metrics=written)


def open_tensorboard(out: Path, start: int) -> Any:
    """A ``SummaryWriter`` on ``out/tensorboard``, or None when the tensorboard package is absent.

    It mirrors metrics.jsonl: a fresh run (``start`` 0) removes the event files of an earlier one in
    the same folder; a resumed run purges the events after ``start`` (``purge_step``: events at
    steps ≥ it are dropped; the line at ``start`` itself was written before the checkpoint)."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # optional extra: pip install -c constraints.txt -e '.[tensorboard]'
        log.debug("tensorboard not installed: no event files")
        return None
    folder = out / TENSORBOARD_DIR
    if start == 0:
        for old in folder.glob("events.out.tfevents.*"):
            old.unlink()
    return SummaryWriter(str(folder), purge_step=start + 1 if start > 0 else None)


def write_scalars(writer: Any, line: dict) -> None:
    """One scalar per numeric key of a metrics line, tagged "<kind>/<key>" ("train/critic",
    "eval/td_train") at the line's step; by kind rather than phase, so that a loss logged in both
    phases stays one curve. Flushed per line (lines come every ``log_every`` steps)."""
    # a curve line per selection: "curve/greedy/success_rate"; its n and seed are no curves
    prefix = f"{line['kind']}/{line['selection']}" if "selection" in line else line["kind"]
    for key, value in line.items():
        if key in ("step", "n", "seed") or isinstance(value, bool) or not isinstance(value, (int, float)):
            continue
        writer.add_scalar(f"{prefix}/{key}", value, line["step"])
    writer.flush()


_TRAINER_STATE = ("sampler.", "rng.", "running.")
"""Checkpoint tensors that are the trainer's, not the algorithm's."""


def _save(out: Path, cfg: TrainConfig, algo: Algorithm, sampler: TransitionSampler, step: int, best: float,
          running: _Running, curve: list[dict]) -> None:
    state = algo.state_tensors()
    state["sampler.weights"] = sampler.weights
    state.update(rng_state(sampler.weights.device))
    sums, count = running.state()
    state.update(sums)
    ck.save_checkpoint(out, step, state, algo.optimizers, {"best_valid": best if best < float("inf") else None,
                                                           "running_count": count, "curve": curve})
    if cfg.family != "bc" or not (out / ck.MODEL_FILE).exists() or best == float("inf"):
        ck.save_model(out, algo.net, cfg.to_dict())
    if algo.has_q:
        ck._atomic_save(algo.target.state_dict(), out / TARGET_FILE)


def _truncate_metrics(path: Path, step: int) -> None:
    """Drop lines after ``step`` (a resumed run rewrites them), or everything on a fresh start."""
    if not path.exists():
        return
    keep = [ln for ln in path.read_text().splitlines() if ln and step > 0 and json.loads(ln)["step"] <= step]
    path.write_text("".join(ln + "\n" for ln in keep))


def load_saved_config(out: Path) -> TrainConfig | None:
    p = Path(out) / ck.CONFIG_FILE
    if not p.exists() or not (Path(out) / ck.CHECKPOINT_DIR / "state.json").exists():
        return None
    d = json.loads(p.read_text())
    d.pop("format", None)
    return TrainConfig.from_dict(d)
