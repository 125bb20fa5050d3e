"""Which generated phantoms (``Phantom.generate(seed)``) are for what, by seed.

- **Held out** (:data:`HELD_OUT_PHANTOM_SEEDS`): the ten phantoms every reported generalisation table is
  evaluated on (``casog eval --phantoms held-out``). Never trained on, never used to choose anything.
- **Validation** (:data:`VALIDATION_PHANTOM_SEEDS`): where hyperparameters and pilots are judged
  (``--phantoms validation``), so that the held-out list stays untouched.
- **Training**: ``casog dataset generate --phantoms N --seed S`` uses :func:`training_phantom_seeds`,
  ``S·10000 + i`` for ``i < N``; a set that would reach a reserved seed is refused.
"""

from __future__ import annotations

HELD_OUT_PHANTOM_SEEDS: tuple[int, ...] = tuple(range(900_000, 900_010))
VALIDATION_PHANTOM_SEEDS: tuple[int, ...] = tuple(range(800_000, 800_010))
RESERVED = range(800_000, 900_010)
"""No training set may take a seed from here (the validation and held-out lists and the gap between)."""
STRIDE = 10_000
NAMED = {"held-out": HELD_OUT_PHANTOM_SEEDS, "validation": VALIDATION_PHANTOM_SEEDS}


def training_phantom_seeds(seed: int, n: int) -> list[int]:
    """The ``n`` phantom seeds of a training set drawn with ``seed``: ``seed·10000 + i``, ``i < n``."""
    if seed < 0 or not 1 <= n <= STRIDE:
        raise ValueError(f"need seed >= 0 and 1 <= n <= {STRIDE}, got seed={seed}, n={n}")
    seeds = [seed * STRIDE + i for i in range(n)]
    reserved = [s for s in seeds if s in RESERVED]
    if reserved:
        raise ValueError(f"--seed {seed} with {n} phantoms would train on reserved phantom seeds "
                         f"({reserved[0]}…; {RESERVED.start}–{RESERVED.stop - 1} are kept for validation and "
                         "held-out evaluation): choose another --seed")
    return seeds


def parse_phantom_seeds(text: str) -> list[int]:
    """``"held-out"``, ``"validation"``, or comma-separated seeds and ranges (``"3,7,10-12"``)."""
    text = text.strip()
    if text in NAMED:
        return list(NAMED[text])
    out: list[int] = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        lo, sep, hi = part.partition("-")
        try:
            a, b = int(lo), int(hi) if sep else int(lo)
        except ValueError:
            raise ValueError(f"phantom seeds are 'held-out', 'validation' or integers and ranges like "
                             f"'3,7,10-12', not {text!r}") from None
        if a < 0 or b < a or b - a >= STRIDE:
            raise ValueError(f"bad phantom seed range {part!r}")
        out.extend(range(a, b + 1))
    if not out:
        raise ValueError("no phantom seeds given")
    return out
