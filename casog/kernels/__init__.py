"""Fused CPU kernels, built from C++ source on first use (``torch.utils.cpp_extension``).

One so far: A-LIX's batch-shared bilinear shift (``alix_shift.cpp``). At the paper's shape the shift of
the four feature maps, forward and backward, took more of an offline-RL update than its convolutions
and matmuls (``bench/train.py``, section 2): the reference in ``casog/nets.py`` (``shift_bilinear``)
makes about ten passes over each map with gathers and lerps; this kernel makes one each way.

The kernel computes the same function as the reference (``tests/test_nets.py`` checks values and
gradients against it, in both memory formats, float32, bf16 and float64) and is used for CPU tensors
outside ``torch.compile``; CUDA tensors, and every case the kernel does not take, use the reference.
``CASOG_ALIX_KERNEL=torch`` turns the kernel off; a machine without a C++ compiler falls back to the
reference with one warning. The first build takes about a minute and is cached by torch
(``TORCH_EXTENSIONS_DIR``, by default ``~/.cache/torch_extensions``).
"""

from __future__ import annotations

import functools
import logging
import math
import os
import shutil
from pathlib import Path
from types import ModuleType

import torch

log = logging.getLogger(__name__)

ENV = "CASOG_ALIX_KERNEL"  # "auto" (default) or "torch" (the reference, no build)
ISA_FLAGS = {"avx2": ["-mavx2", "-mfma", "-mf16c"], "avx512": ["-mavx512f", "-mavx512bw", "-mavx512vl", "-mfma"]}


@functools.cache
def alix_shift_kernel() -> ModuleType | None:
    """The compiled module (``shift_forward``, ``shift_backward``), or None when turned off or unbuildable."""
    choice = os.environ.get(ENV, "auto")
    if choice == "torch":
        return None
    if choice != "auto":
        raise ValueError(f"{ENV} must be 'auto' or 'torch', not {choice!r}")
    try:
        from torch.utils.cpp_extension import load

        if shutil.which("ninja") is None:  # the pip package's binary, when its venv is not on PATH
            import ninja

            os.environ["PATH"] = os.pathsep.join([ninja.BIN_DIR, os.environ.get("PATH", "")])

        # The vector ISA torch itself dispatches to here, named in the build: a cache shared by
        # machines with different CPUs keeps one build per ISA (no -march=native).
        isa = torch.backends.cpu.get_cpu_capability().lower()
        return load(f"casog_alix_shift_{isa}", [str(Path(__file__).with_name("alix_shift.cpp"))],
                    extra_cflags=["-O3", *ISA_FLAGS.get(isa, [])], verbose=False)
    except Exception as exc:  # no compiler, no ninja, a failed build: the reference still works
        log.warning("A-LIX's fused CPU kernel could not be built (%s); using the reference shift", exc)
        return None


def fused_shift_applies(z: torch.Tensor) -> bool:
    """Whether :func:`fused_shift` takes ``z``: a 4-d CPU floating map, outside ``torch.compile``."""
    return (z.device.type == "cpu" and z.dim() == 4 and z.dtype in (torch.float32, torch.bfloat16, torch.float64)
            and not torch.compiler.is_compiling() and alix_shift_kernel() is not None)


def _as_nhwc(t: torch.Tensor, channels_last: bool) -> torch.Tensor:
    """(B, C, H, W) → a contiguous (N, H, W, C′) view the kernel reads: the NHWC view of a
    channels_last map, or (B·C, H, W, 1) of an NCHW one (copying only a map in neither layout)."""
    b, c, h, w = t.shape
    if channels_last:
        return t.contiguous(memory_format=torch.channels_last).permute(0, 2, 3, 1)
    return t.contiguous().view(b * c, h, w, 1)


def _from_nhwc(t: torch.Tensor, shape: torch.Size, channels_last: bool) -> torch.Tensor:
    b, c, h, w = shape
    return t.permute(0, 3, 1, 2) if channels_last else t.view(b, c, h, w)


class _FusedShift(torch.autograd.Function):
    """z (B, C, H, W) shifted by (δ_h, δ_w) — the same function as ``casog.nets.shift_bilinear``."""

    @staticmethod
    def forward(ctx, z, shift):
        kernel = alix_shift_kernel()
        dh, dw = (float(v) for v in shift.detach().tolist())  # a CPU tensor: no device sync
        kh, kw = math.floor(dh), math.floor(dw)
        channels_last = not z.is_contiguous() and z.is_contiguous(memory_format=torch.channels_last)
        ctx.args = (kh, dh - kh, kw, dw - kw)
        ctx.layout = (z.shape, channels_last)
        out = kernel.shift_forward(_as_nhwc(z, channels_last), *ctx.args)
        return _from_nhwc(out, z.shape, channels_last)

    @staticmethod
    def backward(ctx, g):
        shape, channels_last = ctx.layout
        gz = alix_shift_kernel().shift_backward(_as_nhwc(g, channels_last), *ctx.args)
        return _from_nhwc(gz, shape, channels_last), None


def fused_shift(z: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """A-LIX's shift of ``z`` by ``shift`` = (δ_h, δ_w) with the fused kernel (see :func:`fused_shift_applies`)."""
    return _FusedShift.apply(z, shift)
