"""Datasets in other people's formats: LeRobotDataset v3 and Minari, both ways.

``export_dataset(DATASET, OUT, "lerobot")`` writes a dataset folder (``casog dataset generate``'s
layout) in the other format; ``import_dataset(SRC, OUT, "lerobot")`` writes it back as our folder.
Export then import gives the same episodes, array for array, and the same phantoms (the round trip
the tests check). The masks stay lossless in both (PNG in LeRobot's parquet, raw uint8 arrays in
Minari's HDF5); ``rewards[t]`` is the reward of ``actions[t]`` in both, as in ours; the last
observation o_T is kept (Minari: observations[T]; LeRobot: the episode's metadata row).
See ``docs/interchange.md`` for the mapping, field by field.

Each format needs its optional packages (``pip install -c constraints.txt -e '.[interchange]'``):
pyarrow for LeRobot (the files are written without ``lerobot``, whose torch pin conflicts with
ours), minari with h5py for Minari. They are imported only when a format is used.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import cv2
import numpy as np

from casog.data.dataset import Dataset, load_dataset, save_phantom
from casog.data.episode import save_episode

FORMATS = ("lerobot", "minari")

_SAFE_STEM = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


def episode_stem(name: str | None, index: int) -> str:
    """A file stem for an episode read from another format: its recorded name when that is a plain
    file name (no separators, no leading dot), else ``ep<index>``."""
    if name and _SAFE_STEM.match(name) and not name.endswith(".npz"):
        return name
    return f"ep{index:04d}"


def mask_to_png(mask: np.ndarray) -> bytes:
    """(H, W) bool → an 8-bit grayscale PNG (0 / 255): lossless, and every image reader opens it."""
    ok, buf = cv2.imencode(".png", mask.astype(np.uint8) * 255)
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def png_to_mask(data: bytes, shape: tuple[int, int], what: str) -> np.ndarray:
    """A PNG written by :func:`mask_to_png` (or any 8-bit one) → (H, W) bool. The size is read from the
    PNG header and checked against ``shape`` before anything is decoded."""
    if len(data) < 24 or data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        raise ValueError(f"{what}: not a PNG image")
    w, h = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    if (h, w) != tuple(shape):
        raise ValueError(f"{what}: image is {h}x{w}, expected {shape[0]}x{shape[1]}")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    if img is None or img.shape != tuple(shape):
        raise ValueError(f"{what}: unreadable PNG")
    return img > 127


def unique_stems(names: list[str | None]) -> list[str]:
    """:func:`episode_stem` of each name, made unique (a repeated stem gets ``-<index>``)."""
    out, seen = [], set()
    for i, name in enumerate(names):
        stem = episode_stem(name, i)
        if stem in seen:
            stem = f"{stem}-{i:04d}"
        seen.add(stem)
        out.append(stem)
    return out


def _as_dataset(data: str | os.PathLike | Dataset) -> Dataset:
    return data if isinstance(data, Dataset) else load_dataset(data)


def export_dataset(data: str | os.PathLike | Dataset, out: str | os.PathLike, fmt: str, **options) -> Path:
    """Write ``data`` (a dataset folder or a loaded :class:`Dataset`) to ``out`` in format ``fmt``.

    Options: lerobot — ``task`` (the task string), ``overwrite``; minari — ``dataset_id``. Returns the
    folder written (for minari, the dataset's own folder under the ``out`` root)."""
    dataset = _as_dataset(data)
    if fmt == "lerobot":
        from casog.data.interchange.lerobot import write_lerobot

        return write_lerobot(dataset, out, **options)
    if fmt == "minari":
        from casog.data.interchange.minari import write_minari

        return write_minari(dataset, out, **options)
    raise ValueError(f"format must be one of {FORMATS}, not {fmt!r}")


def read_dataset(src: str | os.PathLike, fmt: str, **options) -> Dataset:
    """Read a dataset in format ``fmt``; ``Dataset.paths`` are the episodes' file names (no folder)."""
    if fmt == "lerobot":
        from casog.data.interchange.lerobot import read_lerobot

        return read_lerobot(src, **options)
    if fmt == "minari":
        from casog.data.interchange.minari import read_minari

        return read_minari(src, **options)
    raise ValueError(f"format must be one of {FORMATS}, not {fmt!r}")


def import_dataset(src: str | os.PathLike, out: str | os.PathLike, fmt: str, **options) -> Dataset:
    """Read ``src`` in format ``fmt`` and write it to ``out`` as our dataset folder; returns the folder
    loaded back (so every episode has passed the episode loader's checks)."""
    out = Path(out)
    if out.exists() and any(out.glob("*.npz")):
        raise FileExistsError(f"{out}: already holds episodes (*.npz); import into a new folder")
    dataset = read_dataset(src, fmt, **options)
    for ph in dataset.phantoms.values():
        save_phantom(ph, out)
    for ep, path in zip(dataset.episodes, dataset.paths, strict=True):
        save_episode(ep, out / path.name)
    return load_dataset(out)


__all__ = ["FORMATS", "episode_stem", "export_dataset", "import_dataset", "read_dataset", "unique_stems"]
