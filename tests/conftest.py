"""Session-wide setup for every test folder."""

from __future__ import annotations

import os
import sys
import threading
from pathlib import Path

# Bytecode: the suite starts a few hundred Python processes (casog serve, workers, the trainer, every
# evaluation and TD run, fake trainers), and most of them import torch. Where the environment sets
# PYTHONDONTWRITEBYTECODE (our machines do) and the venv holds no .pyc (uv installs none), each of them
# compiled torch's ~1,300 modules from source again: 2 s per process here, 147 s against 90 s for the
# e2e test alone. The tests' own processes, and the ones they start, cache the bytecode they compile
# (atomically, as Python always does); nothing else in the environment changes.
os.environ.pop("PYTHONDONTWRITEBYTECODE", None)
sys.dont_write_bytecode = False

import pytest  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

# Under pytest-xdist (`-n 2 --dist loadfile`: a file's tests on one worker, so its module fixtures are
# built once) the costliest files are handed out first, so that no worker is left alone with a long one at
# the end; the rest keep their order. In the order of their cost on our 2-core machine (bench/test_durations.py
# over a run's JUnit XML). `--dist loadgroup` does not group here: xdist 3.8 renames the items through
# `Item._nodeid`, which pytest 9 no longer reads.
COSTLY_FIRST = (
    "tests/browser",
    "tests/backend/test_real_trainer.py",
    "tests/test_trainer.py",
    "tests/test_e2e_http.py",
    "tests/backend/test_cli.py",
    "tests/backend/test_jobs.py",
    "tests/backend/test_instances.py",
    "tests/backend/test_hardening_input.py",
    "tests/backend/test_phantoms.py",
    "tests/backend/test_viewer_hardening.py",
    "tests/backend/test_policy_agreement.py",
    "tests/backend/test_two_hosts.py",
    "tests/test_targets.py",
    "tests/backend/test_hostile_inputs.py",
)


def pytest_configure(config: pytest.Config) -> None:
    # xdist hands out the files with the most tests first unless told not to (--loadscope-reorder is its
    # default): the one-test pipelines (e2e, the real trainer) then started last and ran on alone at the end.
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


def pytest_sessionstart(session):
    # A-LIX's C++ kernel (casog/kernels) takes 40 s to build on a cold cache (a clean machine): started here
    # in the background, by one process (the first xdist worker, or a plain run), it is built while the
    # first tests run; a test or a job's trainer that needs it before then waits on the build's lock (its
    # waits are hang bounds, tests/waiting.py). Blocking here made every worker wait the whole build.
    if os.environ.get("PYTEST_XDIST_WORKER", "gw0") == "gw0":
        from casog.kernels import alix_shift_kernel

        threading.Thread(target=alix_shift_kernel, name="alix-kernel-build", daemon=True).start()


def _group(item: pytest.Item) -> str:
    """The file of a test, or the whole of tests/browser/ (ranked together in COSTLY_FIRST)."""
    rel = Path(str(item.path)).resolve().relative_to(ROOT).as_posix()
    return "tests/browser" if rel.startswith("tests/browser/") else rel


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """On an xdist worker (where the tests are collected for distribution): the costliest files first.
    In a plain run: nothing, the order is pytest's."""
    if not hasattr(config, "workerinput"):
        return
    rank = {g: i for i, g in enumerate(COSTLY_FIRST)}
    items.sort(key=lambda it: rank.get(_group(it), len(rank)))  # stable: the order within a file is kept
