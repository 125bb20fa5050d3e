"""One demonstration (or autonomous delivery) as one ``.npz`` file.

See ``docs/episode-format.md``. Observations are binary masks; the guidewire mask of every step is
stored bit-packed (``np.packbits`` over the flattened image), the vessel mask once per phantom beside
the episodes. Nothing is ever unpickled: the loader passes ``allow_pickle=False`` and checks every
field's shape, dtype and value range, raising :class:`EpisodeFormatError` naming the file and field.
"""

from __future__ import annotations

import io
import json
import math
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from casog.files import atomic_open
from casog.sim.actions import N_ACTIONS

FORMAT_VERSION = 1
MAX_STEPS = 10_000  # a sanity bound on one episode's length, far above the simulator's 200
MAX_SIDE = 2048  # largest image side accepted

REQUIRED_META = ("operator_id", "phantom_id", "outcome")
OUTCOMES = ("success", "torque", "exit", "truncated", "stopped", "aborted")
"""``stopped``: ended by the operator; ``aborted``: interrupted (an error, Ctrl-C, a lost connection)."""


class EpisodeFormatError(ValueError):
    """A malformed episode file; the message names the file and the field at fault."""

    def __init__(self, path: str | os.PathLike, field_name: str, problem: str):
        self.path = str(path)
        self.field = field_name
        self.problem = problem
        super().__init__(f"{self.path}: field '{field_name}': {problem}")


@dataclass
class Episode:
    """T actions taken from T+1 observations.

    ``wire[t]`` is the guidewire mask seen before action ``actions[t]``; ``wire[T]`` the one after the
    last action. ``rewards[t]`` is r_t for ``actions[t]``. ``terminated`` means the episode ended in a
    terminal state (success, torque limit, or leaving the model); ``truncated`` that it was cut off.
    """

    wire: np.ndarray  # (T+1, H, W) bool
    actions: np.ndarray  # (T,) int64 in [0, 10)
    rewards: np.ndarray  # (T,) float32
    tip: np.ndarray  # (T+1, 2) float32 pixel (x, y)
    torque: np.ndarray  # (T+1,) float32, motor-torque proxy
    on_path: np.ndarray  # (T+1,) bool, tip on the correct path
    terminated: bool
    truncated: bool
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def length(self) -> int:
        return int(self.actions.shape[0])

    @property
    def image_shape(self) -> tuple[int, int]:
        return int(self.wire.shape[1]), int(self.wire.shape[2])

    @property
    def success(self) -> bool:
        return self.meta.get("outcome") == "success"

    @property
    def total_reward(self) -> float:
        return float(self.rewards.sum())

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The ``.npz`` members (all plain arrays, no objects)."""
        n = self.wire.shape[0]
        return {
            "format_version": np.array(FORMAT_VERSION, dtype=np.int64),
            "image_shape": np.array(self.image_shape, dtype=np.int64),
            "wire_packed": np.packbits(self.wire.reshape(n, -1).astype(bool), axis=1),
            "actions": self.actions.astype(np.int8),
            "rewards": self.rewards.astype(np.float32),
            "tip": self.tip.astype(np.float32),
            "torque": self.torque.astype(np.float32),
            "on_path": self.on_path.astype(bool),
            "terminated": np.array(bool(self.terminated)),
            "truncated": np.array(bool(self.truncated)),
            "meta": np.frombuffer(json.dumps(self.meta, sort_keys=True).encode(), dtype=np.uint8),
        }


def episode_bytes(episode: Episode) -> bytes:
    """The episode's ``.npz`` file as bytes (``np.savez_compressed``: the same episode gives the same bytes,
    its zip members carry no clock time)."""
    buf = io.BytesIO()
    np.savez_compressed(buf, **episode.to_arrays())
    return buf.getvalue()


def save_episode(episode: Episode, path: str | os.PathLike) -> Path:
    """Write atomically: a temporary file in the same folder, then rename over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = episode_bytes(episode)
    with atomic_open(path, fsync=True, mode=0o600) as f:
        f.write(data)
    return path


# ------------------------------------------------------------------------------------------- the rules
# One function per field's rule, shared by the file loader (:func:`episode_from_npz`) and the check of an
# episode built in memory (:func:`check_episode`), so that a file and an object pass the same rules.


def _kind(path: Path, name: str, a: np.ndarray, dtype_kind: str, ndim: int) -> np.ndarray:
    if a.dtype.kind not in dtype_kind:
        raise EpisodeFormatError(path, name, f"dtype {a.dtype} not allowed (expected kind {dtype_kind!r})")
    if a.ndim != ndim:
        raise EpisodeFormatError(path, name, f"expected {ndim} dimensions, got shape {a.shape}")
    return a


def _get(z: Any, path: Path, name: str, dtype_kind: str, ndim: int) -> np.ndarray:
    if name not in z.files:
        raise EpisodeFormatError(path, name, "missing")
    try:
        a = z[name]
    except ValueError as e:  # object arrays refused by allow_pickle=False
        raise EpisodeFormatError(path, name, f"unreadable ({e})") from None
    return _kind(path, name, a, dtype_kind, ndim)


def _actions(path: Path, actions: np.ndarray) -> np.ndarray:
    t = actions.shape[0]
    if not 1 <= t <= MAX_STEPS:
        raise EpisodeFormatError(path, "actions", f"length {t} outside [1, {MAX_STEPS}]")
    if actions.min() < 0 or actions.max() >= N_ACTIONS:
        raise EpisodeFormatError(path, "actions", f"values must lie in [0, {N_ACTIONS})")
    return actions.astype(np.int64)


def _floats(path: Path, name: str, a: np.ndarray, expected: tuple[int, ...]) -> np.ndarray:
    """A float field as stored: float32, checked finite after the cast (1e39 is finite in float64)."""
    a = _kind(path, name, a, "f", len(expected))
    if a.shape != expected:
        raise EpisodeFormatError(path, name, f"expected shape {expected}, got {a.shape}")
    with np.errstate(over="ignore"):
        a = a.astype(np.float32)
    if not np.isfinite(a).all():
        raise EpisodeFormatError(path, name, "contains NaN or infinity")
    return a


def _tip(path: Path, tip: np.ndarray, h: int, w: int) -> np.ndarray:
    if tip.min() < -1 or tip[:, 0].max() > w or tip[:, 1].max() > h:
        raise EpisodeFormatError(path, "tip", f"positions must lie inside the {w}x{h} image")
    return tip


def _torque(path: Path, torque: np.ndarray) -> np.ndarray:
    if torque.min() < 0:
        raise EpisodeFormatError(path, "torque", "must be non-negative")
    return torque


def _on_path(path: Path, on_path: np.ndarray, t: int) -> np.ndarray:
    on_path = _kind(path, "on_path", on_path, "b", 1)
    if on_path.shape != (t + 1,):
        raise EpisodeFormatError(path, "on_path", f"expected shape {(t + 1,)}, got {on_path.shape}")
    return on_path.astype(bool)


def _meta(path: Path, meta: Any) -> dict[str, Any]:
    if not isinstance(meta, dict):
        raise EpisodeFormatError(path, "meta", "must be a JSON object")
    for key in REQUIRED_META:
        if key not in meta:
            raise EpisodeFormatError(path, f"meta.{key}", "missing")
    if meta["outcome"] not in OUTCOMES:
        raise EpisodeFormatError(path, "meta.outcome", f"{meta['outcome']!r} not one of {OUTCOMES}")
    target = meta.get("target")
    if target is not None and not (
            isinstance(target, list) and len(target) == 2
            and all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in target)):
        raise EpisodeFormatError(path, "meta.target", f"must be an [x, y] pair of finite numbers, not {target!r}")
    return meta


def episode_from_npz(z: Any, path: str | os.PathLike = "<memory>") -> Episode:
    """Validate an opened ``np.load`` archive and build the episode."""
    path = Path(path)
    version = int(_get(z, path, "format_version", "iu", 0))
    if version != FORMAT_VERSION:
        raise EpisodeFormatError(path, "format_version", f"unsupported version {version}")
    shape = _get(z, path, "image_shape", "iu", 1)
    if shape.shape != (2,) or not (1 <= shape.min() and shape.max() <= MAX_SIDE):
        raise EpisodeFormatError(path, "image_shape", f"expected two sides in [1, {MAX_SIDE}], got {shape}")
    h, w = int(shape[0]), int(shape[1])
    actions = _actions(path, _get(z, path, "actions", "iu", 1))
    t = actions.shape[0]
    packed = _get(z, path, "wire_packed", "u", 2)
    nbytes = (h * w + 7) // 8
    if packed.dtype != np.uint8 or packed.shape != (t + 1, nbytes):
        raise EpisodeFormatError(
            path, "wire_packed", f"expected uint8 {(t + 1, nbytes)}, got {packed.dtype} {packed.shape}"
        )
    # 0/1 bytes viewed as bool: no second copy of the largest array
    wire = np.unpackbits(packed, axis=1, count=h * w).reshape(t + 1, h, w).view(bool)
    rewards = _floats(path, "rewards", _get(z, path, "rewards", "f", 1), (t,))
    tip = _tip(path, _floats(path, "tip", _get(z, path, "tip", "f", 2), (t + 1, 2)), h, w)
    torque = _torque(path, _floats(path, "torque", _get(z, path, "torque", "f", 1), (t + 1,)))
    on_path = _on_path(path, _get(z, path, "on_path", "b", 1), t)
    terminated = bool(_get(z, path, "terminated", "b", 0))
    truncated = bool(_get(z, path, "truncated", "b", 0))
    raw = _get(z, path, "meta", "u", 1)
    try:
        meta = json.loads(raw.tobytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise EpisodeFormatError(path, "meta", f"not valid JSON ({e})") from None
    return Episode(wire, actions, rewards, tip, torque, on_path, terminated, truncated, _meta(path, meta))


def check_episode(episode: Episode, path: str | os.PathLike = "<memory>") -> Episode:
    """Apply the file format's rules to an episode built in memory (teleoperation, a served delivery,
    the synthetic volunteers): the rules :func:`episode_from_npz` applies to a file, field by field,
    raising :class:`EpisodeFormatError` naming ``path`` and the field. The masks are ``wire``, bool
    (T+1, H, W); ``meta`` must be JSON (``to_arrays`` writes it so).

    Returns the episode as its file loads back: int64 actions, float32 rewards, tip and torque, bool
    flags, and ``meta`` as JSON gives it (tuples become lists) — so what is stored from the object is
    what a reader of its file gets.
    """
    path = Path(path)
    wire = _kind(path, "wire", np.asarray(episode.wire), "b", 3)
    n, h, w = wire.shape
    if not (1 <= min(h, w) and max(h, w) <= MAX_SIDE):
        raise EpisodeFormatError(path, "wire", f"expected two image sides in [1, {MAX_SIDE}], got {(h, w)}")
    actions = _actions(path, _kind(path, "actions", np.asarray(episode.actions), "iu", 1))
    t = actions.shape[0]
    if n != t + 1:
        raise EpisodeFormatError(path, "wire", f"expected {t + 1} masks for {t} actions, got {n}")
    rewards = _floats(path, "rewards", np.asarray(episode.rewards), (t,))
    tip = _tip(path, _floats(path, "tip", np.asarray(episode.tip), (t + 1, 2)), h, w)
    torque = _torque(path, _floats(path, "torque", np.asarray(episode.torque), (t + 1,)))
    on_path = _on_path(path, np.asarray(episode.on_path), t)
    terminated = bool(_kind(path, "terminated", np.asarray(episode.terminated), "b", 0))
    truncated = bool(_kind(path, "truncated", np.asarray(episode.truncated), "b", 0))
    try:
        meta = json.loads(json.dumps(episode.meta, sort_keys=True))
    except (TypeError, ValueError) as e:
        raise EpisodeFormatError(path, "meta", f"not JSON ({e})") from None
    return Episode(wire, actions, rewards, tip, torque, on_path, terminated, truncated, _meta(path, meta))


def load_meta(path: str | os.PathLike) -> dict[str, Any]:
    """An episode file's ``meta`` alone, checked as :func:`load_episode` checks it, without reading its
    masks (what a reader of a dataset's phantoms and targets needs)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            raw = _get(z, path, "meta", "u", 1)
    except EpisodeFormatError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise EpisodeFormatError(path, "<file>", f"not a readable .npz archive ({e})") from None
    try:
        meta = json.loads(raw.tobytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise EpisodeFormatError(path, "meta", f"not valid JSON ({e})") from None
    return _meta(path, meta)


def load_episode(path: str | os.PathLike) -> Episode:
    """Load and validate one episode file."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            return episode_from_npz(z, path)
    except EpisodeFormatError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise EpisodeFormatError(path, "<file>", f"not a readable .npz archive ({e})") from None
