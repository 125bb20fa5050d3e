"""How long a ``cpu`` run takes is said in one place, docs/algorithms.md ("How long a cpu run takes",
with the measurements it comes from); the README, docs/api.md, ``casog train --help``, the preset's
comment and the pages point there instead of repeating a figure (three copies had drifted to 7, 10 and
15 minutes)."""

from __future__ import annotations

import re
from pathlib import Path

from typer.testing import CliRunner

REPO = Path(__file__).resolve().parents[1]
FIGURE = re.compile(r"(about|≈|~|within)\s*\d+(\.\d+)?\s*(min|minutes)\b", re.I)
POINTERS = ["README.md", "docs/api.md", "casog/commands/train.py", "casog/train/config.py", "frontend/jobs.html",
            "frontend/assets/jobs.js", "backend/services/algorithms.py"]


def cpu_mentions(text: str) -> list[str]:
    """The sentences of ``text`` that talk about the cpu preset and give a duration in minutes."""
    return [s for s in re.split(r"(?<=[.;])\s", text) if re.search(r"\bcpu\b", s) and FIGURE.search(s)]


def test_the_duration_is_given_in_one_place() -> None:
    for rel in POINTERS:
        path = REPO / rel
        if path.exists():
            assert cpu_mentions(path.read_text()) == [], rel
    from casog.cli import app

    help_text = CliRunner().invoke(app, ["train", "--help"]).output
    assert cpu_mentions(help_text) == [] and "How long a cpu" in re.sub(r"\s+", " ", help_text)
    doc = (REPO / "docs" / "algorithms.md").read_text()
    section = doc.split("### How long a `cpu` run takes", 1)[1].split("\n#", 1)[0]
    assert re.search(r"≈ 7 min.*bench-train-amx-2026-12-21\.txt", section)
    assert re.search(r"≈ 15 min.*bench-train-noamx-2026-12-20-2\.txt", section)
    for name in re.findall(r"`(docs/results/[^`]+)`", section):
        assert (REPO / name).is_file(), name
    for rel in ("README.md", "docs/api.md"):
        assert "#how-long-a-cpu-run-takes" in (REPO / rel).read_text(), rel
