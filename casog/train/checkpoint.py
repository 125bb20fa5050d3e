"""Checkpoints as safetensors + JSON, never pickle.

A run folder holds:

* ``model.safetensors`` — the online network (what a policy loads), ``config.json`` — the TrainConfig;
* ``checkpoint/`` — the resumable state: ``state.safetensors`` (online + target nets, α, transition
  weights), ``optim.safetensors`` (every optimiser's tensors), ``state.json`` (step, optimiser
  hyperparameters, trainer scalars).

Optimiser state is flattened to ``"<optimiser>/<param index>/<key>"`` tensors; the param groups
(learning rates, betas...) are plain JSON.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from casog.files import atomic_path, atomic_write_text

MODEL_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
CHECKPOINT_DIR = "checkpoint"
FORMAT = "casog-model-v1"


def _atomic_save(tensors: dict[str, torch.Tensor], path: Path, metadata: dict[str, str] | None = None) -> None:
    with atomic_path(path) as tmp:
        save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, str(tmp), metadata=metadata)


def _atomic_json(obj: Any, path: Path) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2))


def save_model(out: Path, net: torch.nn.Module, config: dict) -> None:
    """The deliverable: the online network's weights and the config that rebuilds it."""
    out.mkdir(parents=True, exist_ok=True)
    _atomic_save(net.state_dict(), out / MODEL_FILE, metadata={"format": FORMAT})
    _atomic_json({"format": FORMAT, **config}, out / CONFIG_FILE)


def load_model_tensors(model_dir: Path, device: torch.device | str = "cpu") -> tuple[dict[str, torch.Tensor], dict]:
    model_dir = Path(model_dir)
    cfg = json.loads((model_dir / CONFIG_FILE).read_text())
    if cfg.pop("format", None) != FORMAT:
        raise ValueError(f"{model_dir / CONFIG_FILE}: not a {FORMAT} config")
    return load_file(str(model_dir / MODEL_FILE), device=str(device)), cfg


def optimizer_tensors(name: str, opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    sd = opt.state_dict()
    tensors = {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            tensors[f"{name}/{pid}/{k}"] = v if torch.is_tensor(v) else torch.tensor(v)
    return tensors, {"param_groups": sd["param_groups"]}


def load_optimizer(name: str, opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict) -> None:
    """Restore ``opt``'s state (Adam's moments, its step counts). The hyperparameters of its groups (lr,
    betas, ...) stay those ``opt`` was built with, i.e. the config's: a run resumed with a changed
    ``lr_actor`` (``bench/pilot.py --from``) trains at the new rate. (``Optimizer.load_state_dict``
    alone would put the saved rates back.)"""
    state: dict[int, dict[str, torch.Tensor]] = {}
    prefix = f"{name}/"
    for key, v in tensors.items():
        if key.startswith(prefix):
            _, pid, k = key.split("/", 2)
            state.setdefault(int(pid), {})[k] = v
    saved = meta["param_groups"]
    if len(saved) != len(opt.param_groups):
        raise ValueError(f"optimizer {name!r}: checkpoint has {len(saved)} parameter groups, not {len(opt.param_groups)}")
    current = [{k: v for k, v in g.items() if k != "params"} for g in opt.param_groups]
    opt.load_state_dict({"state": state, "param_groups": saved})
    for g, hyper in zip(opt.param_groups, current, strict=True):
        g.update(hyper)


def save_checkpoint(out: Path, step: int, state: dict[str, torch.Tensor],
                    optimizers: dict[str, torch.optim.Optimizer], extra: dict) -> None:
    ck = out / CHECKPOINT_DIR
    ck.mkdir(parents=True, exist_ok=True)
    opt_tensors, opt_meta = {}, {}
    for name, opt in optimizers.items():
        t, m = optimizer_tensors(name, opt)
        opt_tensors.update(t)
        opt_meta[name] = m
    _atomic_save(state, ck / "state.safetensors")
    _atomic_save(opt_tensors, ck / "optim.safetensors")
    # state.json last: its presence with this step marks a complete checkpoint.
    _atomic_json({"step": step, "optimizers": opt_meta, **extra}, ck / "state.json")


def load_checkpoint(out: Path, device: torch.device) -> tuple[dict, dict[str, torch.Tensor], dict[str, torch.Tensor]] | None:
    ck = out / CHECKPOINT_DIR
    if not (ck / "state.json").exists():
        return None
    meta = json.loads((ck / "state.json").read_text())
    state = load_file(str(ck / "state.safetensors"), device=str(device))
    optim = load_file(str(ck / "optim.safetensors"), device=str(device))
    return meta, state, optim
