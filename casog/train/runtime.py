"""Where and how a run computes: the device, the precision it picks there, and the CPU allocator.

* ``resolve_device("auto")``: CUDA when present, else the CPU.
* ``fast_bf16(device)``: bf16 runs at matrix-unit speed — CUDA with bf16 support, or a CPU with AMX
  (Sapphire Rapids and later). ``precision="auto"`` (the default of every preset) then trains the
  convs and the heads' hidden layers in bf16 with channels_last activations; elsewhere in float32.
* ``keep_freed_memory()``: glibc hands every allocation above its mmap threshold back to the OS when
  it is freed, so each training step page-faults its large activations in again (measured here: a
  ReLU over the 140×140 preset's first feature map, 39 MB, takes 25 ms fresh against 9 ms in reused
  memory). Turning mmap off for the process keeps freed blocks in the heap for the next step.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import logging
import sys

import torch

log = logging.getLogger(__name__)

PRECISIONS = ("auto", "bf16", "fp32")
_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4  # glibc mallopt parameters
_kept = False


def resolve_device(name: str = "auto") -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def fast_bf16(device: torch.device) -> bool:
    """Whether bf16 matmuls and convs run on a matrix unit on ``device`` (AMX on CPU, CUDA bf16)."""
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    if device.type == "cpu":
        amx = getattr(torch.cpu, "_is_amx_tile_supported", None)
        return bool(amx and amx())
    return False


def resolve_precision(cfg, device: torch.device):
    """``cfg`` with ``precision`` resolved into ``net.bf16`` / ``net.channels_last`` for ``device``.

    "auto": bf16 + channels_last where ``fast_bf16``; "bf16": always; "fp32": never. The resolved
    flags are what config.json records, so a run says how it computed.
    """
    if cfg.precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, not {cfg.precision!r}")
    bf16 = cfg.precision == "bf16" or (cfg.precision == "auto" and fast_bf16(device))
    return dataclasses.replace(cfg, net=dataclasses.replace(cfg.net, bf16=bf16, channels_last=bf16))


def rng_state(device: torch.device) -> dict[str, torch.Tensor]:
    """The RNG states a step draws from: torch's CPU generator and, on CUDA, the device's."""
    out = {"rng.cpu": torch.get_rng_state()}
    if device.type == "cuda":
        out["rng.cuda"] = torch.cuda.get_rng_state(device)
    return out


def load_rng_state(tensors: dict[str, torch.Tensor], device: torch.device) -> None:
    """Restore :func:`rng_state` (a checkpoint written before it was kept has none: the re-seeding at
    every ``checkpoint_every`` boundary covers those)."""
    if "rng.cpu" in tensors:
        torch.set_rng_state(tensors["rng.cpu"].cpu().to(torch.uint8))
    if "rng.cuda" in tensors and device.type == "cuda":
        torch.cuda.set_rng_state(tensors["rng.cuda"].cpu().to(torch.uint8), device)


def keep_freed_memory() -> bool:
    """Make glibc keep freed memory in the heap (no mmap, no trimming) for this process; idempotent.
    Returns whether it applied (False off glibc)."""
    global _kept
    if _kept:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        ok = libc.mallopt(_M_MMAP_MAX, 0) == 1 and libc.mallopt(_M_TRIM_THRESHOLD, 2**31 - 1) == 1
    except (OSError, AttributeError):  # not glibc
        return False
    _kept = ok
    if not ok:
        log.debug("mallopt refused; the allocator keeps its defaults")
    return ok
