"""``casog --help`` imports nothing heavy (the commands import what they need when they run), and
``casog train`` takes the ``cpu`` preset where there is no CUDA device."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import typer

from casog.commands.train import default_preset, resolve_config
from casog.train.config import PRESETS
from casog.train.names import CPU_PRESET, GPU_PRESET, PRESET_NAMES

REPO = Path(__file__).resolve().parents[1]
# torch, scipy and the simulator are seconds of imports; numpy and gymnasium come with them; rich is
# typer's help renderer (a fifth of a second): none of them is needed to print the command list
HEAVY = ("torch", "scipy", "numpy", "gymnasium", "casog.sim", "casog.train.config", "rich", "fastapi",
         "sqlalchemy")

PROBE = """
import json, sys
sys.argv = ["casog", *sys.argv[1:]]
from casog.cli import app
try:
    app()
except SystemExit as e:
    code = e.code
print("\\n" + json.dumps({"code": code, "modules": sorted(sys.modules)}))
"""


def run_cli(*args: str) -> tuple[str, dict]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    out = subprocess.run([sys.executable, "-c", PROBE, *args], env=env, cwd=REPO, capture_output=True, text=True,
                         timeout=120, check=True).stdout
    text, _, last = out.rstrip("\n").rpartition("\n")
    return text, json.loads(last)


@pytest.mark.parametrize("args", [("--help",), ("train", "--help"), ("dataset", "--help")])
def test_help_imports_nothing_heavy(args: tuple[str, ...]) -> None:
    text, probe = run_cli(*args)
    assert probe["code"] == 0, text
    heavy = sorted(m for m in probe["modules"] if any(m == h or m.startswith(h + ".") for h in HEAVY))
    assert heavy == [], heavy
    if args == ("--help",):  # the library's commands and the service's (entry points) are all listed
        for name in ("train", "eval", "dataset", "export", "serve", "worker", "upload", "viewer"):
            assert f"\n  {name} " in text, text


def test_the_presets_named_for_the_help_are_the_presets() -> None:
    assert PRESET_NAMES == tuple(PRESETS)


def test_train_defaults_to_the_cpu_preset_without_cuda(monkeypatch) -> None:
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert default_preset("auto") == default_preset("cpu") == CPU_PRESET
    cfg = resolve_config(None, None, None, None, None, [])
    assert (cfg.pretrain_steps, cfg.rl_steps, cfg.device) == (10_000, 2_000, "auto")  # the cpu preset's budget
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert default_preset("auto") == default_preset("cuda:0") == GPU_PRESET
    assert default_preset("cpu") == CPU_PRESET  # --device cpu on a GPU machine: still the cpu budget
    cfg = resolve_config(None, None, None, None, None, [])
    assert (cfg.pretrain_steps, cfg.rl_steps) == (40_000, 50_000)  # the paper's
    # an explicit --preset paper stays the paper's, without CUDA too
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_config(None, "paper", None, None, None, []).rl_steps == 50_000
    with pytest.raises(typer.BadParameter):
        resolve_config(None, "fast", None, None, None, [])


def test_a_spec_is_read_with_the_lazy_imports(tmp_path) -> None:
    """What the worker runs (``casog train --spec run.json``): the spec path needs ``TrainConfig`` at run
    time, not only for the type checker (a lazy import once left it undefined and every job failed)."""
    from casog.train.config import make_config

    spec = tmp_path / "run.json"
    make_config("bc", "smoke", {"seed": 3}).save(spec)
    cfg = resolve_config(None, None, spec, None, None, ["rl_steps=7"])
    assert (cfg.seed, cfg.rl_steps) == (3, 7)
    with pytest.raises(typer.BadParameter, match="spec holds the whole config"):
        resolve_config("bc", None, spec, None, None, [])
