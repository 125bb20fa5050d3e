"""The names of the algorithms and presets, importable without numpy, torch or the simulator: the
command line lists them in its help (``casog --help`` imports nothing heavier than typer).
``casog.train.config`` owns what each name means and checks that its ``PRESETS`` are these."""

from __future__ import annotations

ALGOS = ("casog", "bc", "bcq", "cql", "casog-no-per", "casog-no-alix", "casog-no-pretrain")
"""CASOG, its ablations and the baselines (``casog.train.config.for_algo``)."""

PRESET_NAMES = ("paper", "paper70", "cpu", "smoke")
"""The keys of ``casog.train.config.PRESETS``, in its order."""

GPU_PRESET, CPU_PRESET = "paper", "cpu"
"""``casog train``'s default preset with a CUDA device, and without one."""
