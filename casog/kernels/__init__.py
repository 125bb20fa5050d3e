"""Fused CPU kernels, built from C++ source on first use (``torch.utils.cpp_extension``).

One so far: A-LIX's batch-shared bilinear shift (``alix_shift.cpp``), with the encoder's ReLU before it
fused in. At the paper's shape the shift of
the four feature maps, forward and backward, took more of an offline-RL update than its convolutions
and matmuls (``bench/train.py``, section 2): the reference in ``casog/nets.py`` (``shift_bilinear``)
makes about ten passes over each map with gathers and lerps; this kernel makes one each way.

The kernel computes the same function as the reference (``tests/test_nets.py`` checks values and
gradients against it, in both memory formats, float32, bf16 and float64) and is used for CPU tensors,
under ``torch.compile`` as well (a custom operator the compiler calls as it is); CUDA tensors, and every case the kernel does not take, use the reference.
``CASOG_ALIX_KERNEL=torch`` turns the kernel off; a machine without a C++ compiler falls back to the
reference with one warning. The first build takes about a minute and is cached in
:func:`build_directory` (under ``TORCH_EXTENSIONS_DIR``, by default ``~/.cache/torch_extensions``, one
folder per Python, torch and ISA).

Builds are serialised by an ``flock`` of our own, which the kernel releases when its holder dies. torch's
own baton (a ``lock`` file in the build folder) is not: a build killed mid-way leaves it behind and every
later ``load`` of that name waits for it for ever. Holding our lock, nobody else is building, so a ``lock``
found then is such a leftover and is removed.
"""

from __future__ import annotations

import fcntl
import functools
import logging
import math
import os
import shutil
import sys
import threading
from pathlib import Path
from types import ModuleType

import torch

log = logging.getLogger(__name__)

ENV = "CASOG_ALIX_KERNEL"  # "auto" (default) or "torch" (the reference, no build)
ISA_FLAGS = {"avx2": ["-mavx2", "-mfma", "-mf16c"], "avx512": ["-mavx512f", "-mavx512bw", "-mavx512vl", "-mfma"]}


_THREADS = threading.Lock()
"""Threads of one process (a background build and a first use) take turns: the later one loads the
finished build instead of racing torch's build of the same folder."""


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
        # at::parallel_for is OpenMP in torch's own build; without -fopenmp its pragma is dropped and
        # the kernel runs on one thread (2.6x slower on 2 cores; nothing else changes).
        omp = ["-fopenmp"] if torch._C.has_openmp else []
        name = f"casog_alix_shift_{isa}"
        folder = build_directory(name)
        with _THREADS, (folder / "casog.flock").open("a") as baton:
            fcntl.flock(baton, fcntl.LOCK_EX)  # released by the kernel if this process dies
            (folder / "lock").unlink(missing_ok=True)  # torch's baton, left by a killed build
            return load(name, [str(Path(__file__).with_name("alix_shift.cpp"))], build_directory=str(folder),
                        extra_cflags=["-O3", *ISA_FLAGS.get(isa, []), *omp], extra_ldflags=omp, verbose=False)
    except Exception as exc:  # no compiler, no ninja, a failed build: the reference still works
        log.warning("A-LIX's fused CPU kernel could not be built (%s); using the reference shift", exc)
        return None


def build_directory(name: str) -> Path:
    """Where the extension ``name`` is built and cached (made if missing): one folder per Python and torch
    version, so that a cache shared by two installs never loads a build made against another torch."""
    root = Path(os.environ.get("TORCH_EXTENSIONS_DIR") or Path.home() / ".cache" / "torch_extensions")
    folder = root / f"casog-py{sys.version_info.major}{sys.version_info.minor}-torch{torch.__version__}" / name
    folder.mkdir(parents=True, exist_ok=True)
    return folder


_built: bool | None = None
"""The answer of :func:`kernel_available`'s latest eager call (None before one)."""


def kernel_available() -> bool:
    """Whether the kernel is built (building it on the first call). Under ``torch.compile`` it is the answer
    of an earlier eager call (``False`` without one: the graph then takes the reference), read as a constant
    of the graph; the caller that compiles asks once first (``casog.algos.base``). Not
    ``torch.compiler.assume_constant_result``: that imports torch._dynamo, 1.3 s of every process's start."""
    global _built
    if torch.compiler.is_compiling():
        return bool(_built)
    _built = alix_shift_kernel() is not None  # cached by alix_shift_kernel (its cache_clear starts over)
    return _built


def fused_shift_applies(z: torch.Tensor) -> bool:
    """Whether :func:`fused_shift` takes ``z``: a 4-d CPU floating map. Under ``torch.compile`` too: the
    kernel is a custom operator (``torch.ops.casog.alix_shift``) that the compiler calls as it is."""
    return (z.device.type == "cpu" and z.dim() == 4 and z.dtype in (torch.float32, torch.bfloat16, torch.float64)
            and kernel_available())


def _as_nhwc(t: torch.Tensor, channels_last: bool) -> torch.Tensor:
    """(B, C, H, W) → a contiguous (N, H, W, C′) view the kernel reads: the NHWC view of a
    channels_last map, or (B·C, H, W, 1) of an NCHW one (copying only a map in neither layout)."""
    b, c, h, w = t.shape
    if channels_last:
        return t.contiguous(memory_format=torch.channels_last).permute(0, 2, 3, 1)
    return t.contiguous().view(b * c, h, w, 1)


def _is_channels_last(t: torch.Tensor) -> bool:
    return not t.is_contiguous() and t.is_contiguous(memory_format=torch.channels_last)


def _run(fn: str, t: torch.Tensor, shift: torch.Tensor, extra) -> torch.Tensor:
    """The kernel's ``fn`` on ``t`` (B, C, H, W) by ``shift`` = (δ_h, δ_w), ``extra`` its last argument
    (forward: relu, a bool; backward: the pre-activation or None), returned with the strides of
    ``torch.empty_like(t)`` (what the compiler is told, :func:`_like`)."""
    dh, dw = (float(v) for v in shift.detach().tolist())  # a CPU tensor: no device sync
    kh, kw = math.floor(dh), math.floor(dw)
    channels_last = _is_channels_last(t)
    if isinstance(extra, torch.Tensor):  # the pre-activation, read in the gradient's layout
        extra = _as_nhwc(extra, channels_last)
    out = getattr(alix_shift_kernel(), fn)(_as_nhwc(t, channels_last), kh, dh - kh, kw, dw - kw, extra)
    b, c, h, w = t.shape
    out = out.permute(0, 3, 1, 2) if channels_last else out.view(b, c, h, w)
    if out.stride() != (like := torch.empty_like(t)).stride():  # a map in neither layout (rare)
        out = like.copy_(out)
    return out


@torch.library.custom_op("casog::alix_shift", mutates_args=())
def _shift_op(z: torch.Tensor, shift: torch.Tensor, relu: bool) -> torch.Tensor:
    """z (B, C, H, W) shifted by (δ_h, δ_w) — the same function as ``casog.nets.shift_bilinear`` — or,
    with ``relu``, ReLU(z) shifted, in the same pass."""
    return _run("shift_forward", z, shift, relu)


@torch.library.custom_op("casog::alix_shift_backward", mutates_args=())
def _shift_backward_op(g: torch.Tensor, shift: torch.Tensor, pre: torch.Tensor | None) -> torch.Tensor:
    """The adjoint of ``casog::alix_shift``: ∂L/∂z from ∂L/∂ẑ = ``g``; times [pre > 0] when the forward
    applied ReLU to the pre-activation ``pre``."""
    return _run("shift_backward", g, shift, pre)


@_shift_op.register_fake
def _like(t: torch.Tensor, shift: torch.Tensor, relu: bool) -> torch.Tensor:
    return torch.empty_like(t)


@_shift_backward_op.register_fake
def _like_backward(t: torch.Tensor, shift: torch.Tensor, pre: torch.Tensor | None) -> torch.Tensor:
    return torch.empty_like(t)


def _setup_context(ctx, inputs, output) -> None:
    z, shift, relu = inputs
    ctx.save_for_backward(shift, z if relu else None)
    ctx.channels_last = _is_channels_last(z)


def _backward(ctx, g: torch.Tensor):
    shift, pre = ctx.saved_tensors
    if ctx.channels_last and not _is_channels_last(g):
        # The gradient of a flattened channels_last map arrives in the logical (C, H, W) order (the
        # backward of flatten, often a slice of a wider input's gradient): laid out as the map again,
        # the kernel takes its vectorised NHWC path and hands the conv below the layout it computes in.
        g = g.contiguous(memory_format=torch.channels_last)
    return _shift_backward_op(g, shift, pre), None, None


_shift_op.register_autograd(_backward, setup_context=_setup_context)


def fused_shift(z: torch.Tensor, shift: torch.Tensor, relu: bool = False) -> torch.Tensor:
    """A-LIX's shift of ``z`` (of ReLU(z) with ``relu``) by ``shift`` = (δ_h, δ_w) with the fused kernel
    (see :func:`fused_shift_applies`); ``shift`` is a CPU tensor and gets no gradient."""
    return _shift_op(z, shift.detach(), relu)
