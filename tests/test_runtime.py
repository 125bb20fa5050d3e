"""Device and precision choices (casog/train/runtime.py), and the rule that keeps the library
device-agnostic: the CUDA path is the CPU path with another ``torch.device``, so the CPU tests
exercise it (this machine has no GPU; bench/gpu.sh measures on one)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch

from casog.train import make_config
from casog.train import runtime as R

CASOG = Path(__file__).resolve().parents[1] / "casog"


def test_no_device_literals_outside_runtime():
    """No ``.cuda()``, ``.cpu()`` on training tensors, ``device="cuda"`` or ``torch.cuda.*`` calls in the
    library but in runtime.py: every tensor is created on the device of the data it works with."""
    bad = re.compile(r"\.cuda\(|torch\.cuda\.|device=\"cuda|device='cuda")
    hits = [f"{p.relative_to(CASOG)}:{i}" for p in CASOG.rglob("*.py") if p.name != "runtime.py"
            for i, line in enumerate(p.read_text().splitlines(), 1) if bad.search(line)]
    assert hits == []


def test_resolve_device(monkeypatch):
    assert R.resolve_device("cpu") == torch.device("cpu")
    assert R.resolve_device("cuda:1") == torch.device("cuda", 1)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert R.resolve_device("auto") == torch.device("cuda")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert R.resolve_device("auto") == torch.device("cpu")


@pytest.mark.parametrize("bf16_ok", [True, False])
def test_auto_precision_follows_the_device(monkeypatch, bf16_ok):
    cfg = make_config("casog", "smoke")
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda: bf16_ok)
    net = R.resolve_precision(cfg, torch.device("cuda")).net
    assert (net.bf16, net.channels_last) == (bf16_ok, bf16_ok)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: bf16_ok)
    assert R.resolve_precision(cfg, torch.device("cpu")).net.bf16 is bf16_ok
    forced = make_config("casog", "smoke", precision="fp32")
    assert R.resolve_precision(forced, torch.device("cuda")).net.bf16 is False
    assert R.resolve_precision(make_config("casog", "smoke", precision="bf16"), torch.device("cpu")).net.bf16
    with pytest.raises(ValueError, match="precision"):
        make_config("casog", "smoke", precision="fp16")


def test_keep_freed_memory_is_idempotent():
    first = R.keep_freed_memory()
    assert R.keep_freed_memory() is first
