"""Datasets in other people's formats: LeRobotDataset v3 and Minari, both ways.

``export_dataset(DATASET, OUT, "lerobot")`` writes a dataset folder (``casog dataset generate``'s
layout) in the other format; ``import_dataset(SRC, OUT, "lerobot")`` writes it back as our folder.
Export then import gives the same episodes, array for array, and the same phantoms (the round trip
the tests check). The masks stay lossless in both (PNG in LeRobot's parquet, raw uint8 arrays in
Minari's HDF5); ``rewards[t]`` is the reward of ``actions[t]`` in both, as in ours; the last
observation o_T is kept (Minari: observations[T]; LeRobot: the episode's metadata row).
See ``docs/interchange.md`` for the mapping, field by field.

Reading files from elsewhere (a server's upload): ``read_dataset(..., limits=ReadLimits(...))`` checks
the episode count first, then every declared size (parquet row groups, HDF5 dataset shapes, PNG
headers) against the limits before anything is decoded, and refuses a field of the wrong type (an
action that is a float or a string) rather than converting it. A refusal is a :class:`DatasetTooLarge`
or a :class:`DatasetFormatError` naming the file (relative to the folder read) and the field.

Each format needs its optional packages (``pip install -c constraints.txt -e '.[interchange]'``):
pyarrow for LeRobot (the files are written without ``lerobot``, whose torch pin conflicts with
ours), minari with h5py for Minari. They are imported only when a format is used.
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from casog.data.dataset import Dataset, load_dataset, save_phantom
from casog.data.episode import MAX_SIDE, save_episode

FORMATS = ("lerobot", "minari")
MAX_JSON_BYTES = 16 << 20
"""A metadata file (``info.json``, Minari's ``metadata.json``, a phantom's graph) read whole: at most this."""
MAX_PHANTOMS = 64


class InterchangeError(ValueError):
    """A dataset refused by a reader: ``member`` is the file at fault relative to the folder read,
    ``field`` the field (column, dataset, key) where there is one."""

    def __init__(self, member: str, problem: str, field: str | None = None):
        super().__init__(f"{member}: {problem}")
        self.member, self.problem, self.field = member, problem, field


class DatasetTooLarge(InterchangeError):
    """A count or a declared size over the reader's :class:`ReadLimits`, found before decoding."""


class DatasetFormatError(InterchangeError):
    """A file that is not what the format says (or not what casog writes): a missing field, a wrong type."""


@dataclass(frozen=True)
class ReadLimits:
    """What a reader may take in, checked from metadata before anything is decoded (``None``: no bound)."""

    max_episodes: int | None = None
    max_bytes: int | None = None
    """What reading may allocate: the declared decoded sizes (parquet row groups uncompressed, HDF5
    datasets' shape x item size, the masks' pixels), summed over the dataset."""

    def episodes(self, member: str, n: int, field: str) -> None:
        if self.max_episodes is not None and n > self.max_episodes:
            raise DatasetTooLarge(member, f"{n} episodes, more than the limit of {self.max_episodes}", field)

    def bytes(self, member: str, n: int, what: str, field: str | None = None) -> None:
        if self.max_bytes is not None and n > self.max_bytes:
            raise DatasetTooLarge(member, f"{what}: {n} bytes, more than the limit of {self.max_bytes}", field)


def relative(path: Path, root: Path) -> str:
    """``path`` as named in errors: relative to the folder read (never a path of the reading machine)."""
    try:
        return path.relative_to(root).as_posix()
    except ValueError:
        return path.name


def read_json(path: Path, root: Path) -> dict:
    """A JSON object from a metadata file, its size bounded before it is read."""
    member = relative(path, root)
    if not path.is_file():
        raise DatasetFormatError(member, "missing")
    if path.stat().st_size > MAX_JSON_BYTES:
        raise DatasetTooLarge(member, f"{path.stat().st_size} bytes of JSON, more than {MAX_JSON_BYTES}")
    try:
        out = json.loads(path.read_bytes())
    except (ValueError, UnicodeDecodeError) as e:
        raise DatasetFormatError(member, f"not JSON ({e})") from None
    if not isinstance(out, dict):
        raise DatasetFormatError(member, "not a JSON object")
    return out


def image_shape(member: str, value: object, field: str) -> tuple[int, int]:
    """(H, W) from a declared shape (``[H, W, ...]``), each side an integer in [1, MAX_SIDE]."""
    if not isinstance(value, (list, tuple)) or len(value) < 2 or not all(
            isinstance(v, int) and not isinstance(v, bool) for v in value[:2]):
        raise DatasetFormatError(member, f"{field}: expected a shape [height, width, ...], got {value!r}"[:300], field)
    h, w = int(value[0]), int(value[1])
    if max(h, w) > MAX_SIDE:
        raise DatasetTooLarge(member, f"{field}: images of {h}x{w}, a side more than the limit of {MAX_SIDE}", field)
    if min(h, w) < 1:
        raise DatasetFormatError(member, f"{field}: images of {h}x{w}", field)
    return h, w


def png_size(data: bytes) -> tuple[int, int] | None:
    """(H, W) from a PNG's IHDR (the first chunk), or ``None`` when ``data`` is not a PNG."""
    if len(data) < 24 or data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        return None
    return int.from_bytes(data[20:24], "big"), int.from_bytes(data[16:20], "big")


def checked_phantom(json_path: Path, root: Path):
    """A phantom from its graph JSON and the vessel-mask PNG beside it, both checked before decoding:
    the declared shape's sides (at most MAX_SIDE) and the PNG's size from its header, equal to it."""
    from casog.sim.phantom import Phantom

    member = relative(json_path, root)
    d = read_json(json_path, root)
    shape = image_shape(member, d.get("shape"), "shape")
    png = json_path.with_suffix(".png")
    if png.exists():
        with open(png, "rb") as f:
            size = png_size(f.read(24))
        if size != shape:
            raise DatasetFormatError(relative(png, root), f"vessel mask is {size} (a PNG's height, width), "
                                     f"the phantom's shape is {shape}", "vessel_mask")
    return Phantom.load(json_path)


def decoded_bytes(*shapes: tuple[int, ...], itemsize: int = 1) -> int:
    """Bytes of arrays of these shapes (Python ints: no overflow)."""
    return sum(math.prod(s) for s in shapes) * itemsize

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


def png_to_mask(data: bytes, shape: tuple[int, int], what: str, member: str = "<memory>",
                field: str | None = None) -> np.ndarray:
    """A PNG written by :func:`mask_to_png` (or any 8-bit one) → (H, W) bool. The size is read from the
    PNG header and checked against ``shape`` before anything is decoded."""
    size = png_size(data) if isinstance(data, bytes) else None
    if size is None:
        raise DatasetFormatError(member, f"{what}: not a PNG image", field)
    if size != tuple(shape):
        raise DatasetFormatError(member, f"{what}: image is {size[0]}x{size[1]}, expected {shape[0]}x{shape[1]}",
                                 field)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    if img is None or img.shape != tuple(shape):
        raise DatasetFormatError(member, f"{what}: unreadable PNG", field)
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


MAPPING_HINT = ("a dataset from elsewhere needs a mapping (casog import --mapping FILE, or the 'mapping' field of "
                "POST /imports) naming its wire mask or camera image, its action and its phantom: see "
                "docs/interchange.md")


def read_dataset(src: str | os.PathLike, fmt: str, mapping=None, phantoms=None, **options) -> Dataset:
    """Read a dataset in format ``fmt``; ``Dataset.paths`` are the episodes' file names (no folder).
    Options: ``limits`` (:class:`ReadLimits`) for files from elsewhere; minari — ``dataset_id``.

    Without ``mapping`` the dataset must be one ``casog export`` wrote. With one (a
    :class:`~casog.data.interchange.outside.Mapping`, a dict, or a JSON file's path), any LeRobot v3 or
    Minari dataset whose spaces fit is read through it (:mod:`casog.data.interchange.outside`);
    ``phantoms`` looks a phantom id up (default: :func:`~casog.data.interchange.outside.default_phantoms`)."""
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, not {fmt!r}")
    if mapping is not None:
        from casog.data.interchange import outside

        if not isinstance(mapping, outside.Mapping):
            mapping = outside.load_mapping(mapping)
        phantoms = phantoms or outside.default_phantoms
        if fmt == "lerobot":
            return outside.read_lerobot_outside(src, mapping, phantoms, limits=options.get("limits"))
        return outside.read_minari_outside(src, mapping, phantoms, dataset_id=options.get("dataset_id"),
                                           limits=options.get("limits"))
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


__all__ = ["FORMATS", "DatasetFormatError", "DatasetTooLarge", "InterchangeError", "ReadLimits", "episode_stem",
           "export_dataset", "import_dataset", "read_dataset", "unique_stems"]
