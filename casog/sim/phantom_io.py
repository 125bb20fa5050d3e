"""A phantom on disk: ``<id>.json`` (its definition, :meth:`Phantom.to_json`) beside ``<id>.png`` (its
vessel mask, white on black), and binary mask images read back."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from casog.files import atomic_path, atomic_write_text
from casog.sim.errors import PhantomError


def read_mask(path: str | os.PathLike) -> np.ndarray | None:
    """(H, W) bool: the pixels over 127 of a greyscale image; ``None`` when it is not a readable image."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        return None
    return img > 127


def write_files(folder: str | os.PathLike, name: str, definition: dict, mask: np.ndarray) -> Path:
    """Write ``<folder>/<name>.json`` (``definition``) and ``<folder>/<name>.png`` (``mask``), atomically."""
    import cv2

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    js, png = folder / f"{name}.json", folder / f"{name}.png"
    with atomic_path(png, suffix=".png") as tmp:  # cv2 picks the format from the name's end
        cv2.imwrite(str(tmp), mask.astype(np.uint8) * 255)
    atomic_write_text(js, json.dumps(definition))
    return js


def read_files(json_path: str | os.PathLike) -> tuple[dict, np.ndarray | None]:
    """The definition in ``json_path`` and the mask of the ``.png`` beside it (``None`` when there is none)."""
    json_path = Path(json_path)
    try:
        d = json.loads(json_path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise PhantomError(f"{json_path}: unreadable phantom ({e})") from None
    png = json_path.with_suffix(".png")
    mask = None
    if png.exists():
        mask = read_mask(png)
        if mask is None:
            raise PhantomError(f"{png}: unreadable vessel mask")
    return d, mask
