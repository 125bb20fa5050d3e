"""Run the ``casog`` CLI from another checkout (a ``git worktree`` at a fixed commit), not this one.

    .venv/bin/python bench/from_worktree.py ../repro2 reproduce --preset cpu --data data/demos --out runs/repro2 ...

Long runs (``casog reproduce``) go on in the background from a worktree at a fixed commit so that edits
here do not change them midway. ``PYTHONPATH=../repro2`` alone is not enough: the editable install of
this checkout puts its own finder ahead of ``sys.path``, so ``import casog`` would still load this
checkout. This script removes that finder, puts the worktree first and checks where ``casog`` came from.
"""

from __future__ import annotations

import sys
from pathlib import Path


def main() -> None:
    if len(sys.argv) < 2 or sys.argv[1] in ("-h", "--help"):
        print(__doc__.strip())
        sys.exit(0 if len(sys.argv) >= 2 else 2)
    tree = Path(sys.argv[1]).resolve()
    if not (tree / "casog" / "__init__.py").is_file():
        sys.exit(f"{tree}: not a casog checkout (no casog/__init__.py)")
    sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in f"{getattr(f, '__module__', '')} {f!r}"]
    sys.path.insert(0, str(tree))
    import casog

    if not Path(casog.__file__).resolve().is_relative_to(tree):
        sys.exit(f"casog was imported from {casog.__file__}, not from {tree}")
    from casog.cli import app

    sys.argv = ["casog", *sys.argv[2:]]
    app()


if __name__ == "__main__":
    main()
