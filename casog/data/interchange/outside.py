"""LeRobot v3 and Minari datasets that casog did not write, read through a mapping.

A mapping (a JSON object, ``casog import --mapping FILE`` or the ``mapping`` field of ``POST /imports``)
names what is what in the other dataset; docs/interchange.md has the format and an example::

    {"wire": "observation.images.wire",                 # guidewire mask: a key (+ "channel")
     "vessel": "observation.images.vessel",             # optional: checked against the phantom's mask
     "image": "observation.images.top",                 # or camera frames, turned into masks by casog.sim.preprocess
     "action": "action",                                # an integer key
     "actions": {"0": "forward", "1": "backward"},      # optional: dataset value -> casog action (name or index)
     "reward": "next.reward",                           # a key, a number, or "tip": computed from the tip track
     "tip": {"key": "observation.state", "index": [0, 1]},   # optional: else read off the wire mask
     "torque": {"key": "observation.state", "index": [2]},   # optional: else 0
     "phantom": {"id": "default"},                      # or {"mask": "vessel.png", "outset": [x, y], "target": [x, y], "id": "..."}
     "operator_id": "lab-a", "outcome": "success"}      # optional

Every episode becomes a casog episode on the phantom: the observation's channel 0 is the phantom's
vessel mask, channel 1 the mapped wire mask (or the wire that :func:`casog.sim.preprocess.preprocess`
finds in the mapped camera frame). A missing tip is read off the wire mask the way the synthetic
volunteers read it (:class:`casog.demos.volunteers.Eye`: the deepest centreline node the wire covers
from the inlet); ``on_path`` always, and the rewards when the mapping says ``"reward": "tip"`` (the
default where the dataset has none), come from the tip track with the simulator's reward rule
(:func:`casog.sim.physics.track_rewards`).

A LeRobot episode of T rows has T observations and no observation after its last action: it becomes
T - 1 actions, the last row's observation being o_T (its action and reward are dropped). A Minari
episode keeps its T + 1 observations.

The bounds of :mod:`casog.data.interchange` hold: the episode count first (``info.json`` /
``metadata.json``), then every declared size from metadata (parquet row groups, HDF5 shapes, the
declared image size times the frames, each image's header) before anything is decoded, and strict
types (an action key that holds floats or strings is refused, never cast). Whatever does not fit is
refused with a :class:`~casog.data.interchange.DatasetFormatError` whose message says which mapping
key to set and to what.
"""

from __future__ import annotations

import io
import json
import math
import os
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from casog.data.dataset import Dataset
from casog.data.episode import MAX_STEPS, OUTCOMES, Episode, check_episode
from casog.data.interchange import (
    MAX_JSON_BYTES,
    DatasetFormatError,
    DatasetTooLarge,
    ReadLimits,
    decoded_bytes,
    image_shape,
    png_size,
    read_json,
    relative,
)
from casog.sim.actions import ACTION_NAMES, N_ACTIONS
from casog.sim.phantom import Phantom, PhantomError

MAPPING_KEYS = ("wire", "vessel", "image", "action", "actions", "reward", "tip", "torque", "phantom",
                "operator_id", "outcome")
MAX_MASK_PNG_BYTES = 8 << 20
VESSEL_MIN_IOU = 0.8
"""A mapped vessel mask (or the vessel a camera frame shows) must overlap the phantom's this much."""
ACTION_HELP = ("casog's actions are indices 0-9 into its table (" + ", ".join(
    f"{i} {ACTION_NAMES[i]}" for i in range(N_ACTIONS)) + ")")


class MappingError(DatasetFormatError):
    """A mapping that is not well formed (``member`` is ``mapping``, ``field`` the mapping key)."""

    def __init__(self, key: str, problem: str):
        super().__init__("mapping", f"{key}: {problem}", f"mapping.{key}")


# ------------------------------------------------------------------------------------- the mapping
@dataclass(frozen=True)
class Field:
    """One thing in the other dataset: a key (LeRobot feature; Minari ``observations``,
    ``observations/<sub>``, ``infos/<name>``, ``actions``, ``rewards``), and optionally which channel of
    an image or which entries of a vector."""

    key: str
    channel: int | None = None
    index: tuple[int, ...] | None = None


@dataclass(frozen=True)
class PhantomSpec:
    id: str | None = None
    mask: str | None = None
    """a vessel-mask image (PNG) inside the dataset folder, skeletonised into a phantom"""
    outset: tuple[float, float] | None = None
    target: tuple[float, float] | None = None


@dataclass(frozen=True)
class Mapping:
    phantom: PhantomSpec
    wire: Field | None = None
    vessel: Field | None = None
    image: Field | None = None
    action: Field | None = None
    actions: dict[int, int] | None = None
    reward: Field | float | str | None = None
    """a key, a constant, ``"tip"`` (computed from the tip track) or ``None`` (the format's reward key
    when the dataset has one, else ``"tip"``)"""
    tip: Field | None = None
    torque: Field | None = None
    operator_id: str | None = None
    outcome: str | None = None


def _field(name: str, value: object, vector: bool = False) -> Field | None:
    if value is None:
        return None
    if isinstance(value, str) and 0 < len(value) <= 200:
        return Field(value)
    if not isinstance(value, dict) or not isinstance(value.get("key"), str) or not value["key"]:
        raise MappingError(name, 'expected a key ("observation.state") or {"key": ..., "channel": n} / '
                           '{"key": ..., "index": [i, j]}')
    unknown = set(value) - {"key", "channel", "index"}
    if unknown:
        raise MappingError(name, f"unknown entries {sorted(unknown)} (key, channel, index)")
    channel, index = value.get("channel"), value.get("index")
    if channel is not None and (not isinstance(channel, int) or isinstance(channel, bool) or not 0 <= channel < 64):
        raise MappingError(name, f"channel must be an integer in [0, 64), not {channel!r}"[:200])
    if index is not None:
        if (not isinstance(index, list) or not 1 <= len(index) <= 2
                or not all(isinstance(i, int) and not isinstance(i, bool) and 0 <= i < 4096 for i in index)):
            raise MappingError(name, f"index must be a list of one or two entry numbers, not {index!r}"[:200])
        index = tuple(index)
    return Field(value["key"][:200], channel, index)


def _point(name: str, value: object) -> tuple[float, float] | None:
    if value is None:
        return None
    if (not isinstance(value, list) or len(value) != 2
            or not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in value)):
        raise MappingError(name, f"expected [x, y] in pixels, not {value!r}"[:200])
    return float(value[0]), float(value[1])


def _action_table(value: object) -> dict[int, int] | None:
    if value is None:
        return None
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else None
    if items is None or not 1 <= len(value) <= 1024:
        raise MappingError("actions", 'expected {"<dataset value>": "<casog action name or index>", ...} or a list '
                           f"by dataset value; {ACTION_HELP}")
    out = {}
    for k, v in items:
        try:
            src = int(k)
        except (TypeError, ValueError):
            raise MappingError("actions", f"{str(k)[:40]!r} is not an integer dataset value") from None
        if isinstance(v, str) and v in ACTION_NAMES[:N_ACTIONS]:
            out[src] = ACTION_NAMES.index(v)
        elif isinstance(v, int) and not isinstance(v, bool) and 0 <= v < N_ACTIONS:
            out[src] = v
        else:
            raise MappingError("actions", f"value {src} maps to {str(v)[:40]!r}, not a casog action; {ACTION_HELP}")
    return out


def parse_mapping(d: object) -> Mapping:
    """A :class:`Mapping` from its JSON object; a :class:`MappingError` names the key at fault."""
    if not isinstance(d, dict):
        raise MappingError("mapping", "expected a JSON object")
    unknown = sorted(set(d) - set(MAPPING_KEYS))
    if unknown:
        raise MappingError(str(unknown[0])[:60], f"unknown key; the keys are {', '.join(MAPPING_KEYS)}")
    ph = d.get("phantom")
    if isinstance(ph, str):
        ph = {"id": ph}
    if not isinstance(ph, dict) or not (ph.get("id") or ph.get("mask")):
        raise MappingError("phantom", 'missing: name the phantom the episodes ran on, {"id": "<registered phantom '
                           'id>"} or {"mask": "<vessel-mask PNG in the dataset folder>", "outset": [x, y], '
                           '"target": [x, y]}')
    unknown = set(ph) - {"id", "mask", "outset", "target"}
    if unknown:
        raise MappingError("phantom", f"unknown entries {sorted(unknown)} (id, mask, outset, target)")
    for k in ("id", "mask"):
        if ph.get(k) is not None and (not isinstance(ph[k], str) or not 0 < len(ph[k]) <= 200):
            raise MappingError(f"phantom.{k}", "expected a string")
    spec = PhantomSpec(ph.get("id"), ph.get("mask"), _point("phantom.outset", ph.get("outset")),
                       _point("phantom.target", ph.get("target")))
    if spec.mask and (spec.outset is None or spec.target is None):
        raise MappingError("phantom", "a phantom from a mask needs \"outset\" and \"target\" ([x, y] pixels inside "
                           "a vessel: where the wire enters and where the delivery goes)")
    reward = d.get("reward")
    if isinstance(reward, bool) or (isinstance(reward, int | float) and not math.isfinite(reward)):
        raise MappingError("reward", "expected a key, a finite number or \"tip\"")
    if not (reward is None or reward == "tip" or isinstance(reward, int | float)):
        reward = _field("reward", reward)
    outcome = d.get("outcome")
    if outcome is not None and outcome not in OUTCOMES:
        raise MappingError("outcome", f"{str(outcome)[:40]!r} is not one of {', '.join(OUTCOMES)}")
    operator = d.get("operator_id")
    if operator is not None and (not isinstance(operator, str) or not 0 < len(operator) <= 100):
        raise MappingError("operator_id", "expected a string of at most 100 characters")
    m = Mapping(phantom=spec, wire=_field("wire", d.get("wire")), vessel=_field("vessel", d.get("vessel")),
                image=_field("image", d.get("image")), action=_field("action", d.get("action")),
                actions=_action_table(d.get("actions")), reward=float(reward) if isinstance(reward, int | float)
                else reward, tip=_field("tip", d.get("tip")), torque=_field("torque", d.get("torque")),
                operator_id=operator, outcome=outcome)
    if m.wire is not None and m.image is not None:
        raise MappingError("image", "give either \"wire\" (a guidewire mask) or \"image\" (camera frames), not both")
    return m


def load_mapping(source: str | os.PathLike | bytes | dict) -> Mapping:
    """A mapping from a JSON file, its bytes, or the object itself (at most 16 MiB of JSON)."""
    if isinstance(source, dict):
        return parse_mapping(source)
    data = source if isinstance(source, bytes) else Path(source).read_bytes()[: MAX_JSON_BYTES + 1]
    if len(data) > MAX_JSON_BYTES:
        raise DatasetTooLarge("mapping", f"more than {MAX_JSON_BYTES} bytes of JSON", "mapping")
    try:
        return parse_mapping(json.loads(data))
    except (ValueError, UnicodeDecodeError) as e:
        if isinstance(e, DatasetFormatError):
            raise
        raise MappingError("mapping", f"not JSON ({e})") from None


# ------------------------------------------------------------------------------------- phantoms
def default_phantoms(pid: str) -> Phantom | None:
    """The phantoms the library knows by id alone: ``default`` and ``generated-<seed>``."""
    if pid == Phantom.default().id:
        return Phantom.default()
    if pid.startswith("generated-") and pid[10:].isdigit() and len(pid) < 20:
        return Phantom.generate(int(pid[10:]))
    return None


def _mask_phantom(src: Path, spec: PhantomSpec) -> Phantom:
    name = PurePosixPath(spec.mask)
    if name.is_absolute() or ".." in name.parts or "\\" in spec.mask:
        raise MappingError("phantom.mask", "must name a file inside the dataset folder (no '..', not absolute)")
    path = src.joinpath(*name.parts)
    if not path.is_file():
        raise MappingError("phantom.mask", f"{spec.mask!r} is not a file in the dataset folder")
    with open(path, "rb") as f:
        head = f.read(24)
    size = png_size(head)
    if size is None:
        raise MappingError("phantom.mask", f"{spec.mask!r} is not a PNG image")
    if max(size) > 2048 or path.stat().st_size > MAX_MASK_PNG_BYTES:
        raise DatasetTooLarge(spec.mask, f"a mask of {size[0]}x{size[1]} px ({path.stat().st_size} bytes); at most "
                              f"2048 px a side and {MAX_MASK_PNG_BYTES} bytes", "mapping.phantom.mask")
    try:
        ph = Phantom.from_mask(path, spec.outset, spec.target, pid=spec.id or f"mask-{path.stem}"[:64])
        ph.check()
    except PhantomError as e:
        raise MappingError("phantom", str(e).replace(str(path), spec.mask)) from None
    return ph


def resolve_phantom(src: Path, spec: PhantomSpec, phantoms: Callable[[str], Phantom | None]) -> Phantom:
    if spec.mask:
        return _mask_phantom(src, spec)
    ph = phantoms(spec.id)
    if ph is None:
        raise MappingError("phantom.id", f"no phantom {spec.id!r} here: register it first, or give its vessel mask "
                           '({"mask": "<png>", "outset": [x, y], "target": [x, y]})')
    return ph


# ------------------------------------------------------------------------------------- images
def decode_image(data: object, what: str, member: str, key: str, shape: tuple[int, ...]) -> np.ndarray:
    """A PNG or JPEG image → uint8 array of ``shape`` ((H, W) or (H, W, C)); the size (from the header,
    without decoding) must be the declared one."""
    from PIL import Image

    if not isinstance(data, bytes | bytearray):
        raise DatasetFormatError(member, f"{what}: no image bytes (images must be embedded in the file)", key)
    try:
        img = Image.open(io.BytesIO(data))
    except (OSError, ValueError, Image.DecompressionBombError):
        raise DatasetFormatError(member, f"{what}: not a PNG or JPEG image", key) from None
    if img.format not in ("PNG", "JPEG"):
        raise DatasetFormatError(member, f"{what}: a {img.format} image; PNG or JPEG are read", key)
    if img.size != (shape[1], shape[0]):
        raise DatasetFormatError(member, f"{what}: image is {img.size[1]}x{img.size[0]}, declared "
                                 f"{shape[0]}x{shape[1]}", key)
    channels = shape[2] if len(shape) == 3 else 1
    try:
        a = np.asarray(img.convert("L" if channels == 1 else "RGB"), dtype=np.uint8)
    except (OSError, ValueError):
        raise DatasetFormatError(member, f"{what}: unreadable image", key) from None
    return a.reshape(shape) if len(shape) == 3 and channels == 1 else a


def _to_mask(a: np.ndarray) -> np.ndarray:
    """0/1 or 0/255 (or bool) data → bool."""
    if a.dtype == bool:
        return a
    return a > (127 if a.size and a.max() > 1 else 0)


def _plane(a: np.ndarray, hw: tuple[int, int], f: Field, name: str, member: str) -> np.ndarray:
    """(N, H, W) from (N, H, W), (N, H, W, C) or (N, C, H, W) data: the mapped channel (or the only one)."""
    if a.ndim == 3 and a.shape[1:] == hw:
        return a
    if a.ndim == 4:
        if a.shape[1:3] == hw:
            axis = 3
        elif a.shape[2:] == hw:
            axis = 1
        else:
            axis = None
        if axis is not None:
            c = a.shape[axis]
            if f.channel is None and c != 1:
                raise MappingError(name, f"{f.key!r} has {c} channels: say which one ({{\"key\": {f.key!r}, "
                                   "\"channel\": n}})")
            ch = f.channel or 0
            if ch >= c:
                raise MappingError(name, f"{f.key!r} has {c} channels, no channel {ch}")
            return np.take(a, ch, axis=axis)
    raise DatasetFormatError(member, f"{f.key!r}: images of shape {a.shape[1:]}; the phantom is {hw[0]}x{hw[1]}: "
                             f"a mask for \"{name}\" must be {hw[0]}x{hw[1]} (H, W), (H, W, C) or (C, H, W)",
                             f"mapping.{name}")


def _frames(a: np.ndarray, f: Field, member: str) -> np.ndarray:
    """(N, H, W, 3) RGB uint8 camera frames from (N, H, W, 3) or (N, 3, H, W) data."""
    if a.dtype != np.uint8:
        raise DatasetFormatError(member, f"{f.key!r}: {a.dtype}; camera frames for \"image\" are uint8 RGB",
                                 "mapping.image")
    if a.ndim == 4 and a.shape[3] == 3:
        return a
    if a.ndim == 4 and a.shape[1] == 3:
        return a.transpose(0, 2, 3, 1)
    raise DatasetFormatError(member, f"{f.key!r}: shape {a.shape[1:]}; camera frames for \"image\" are (H, W, 3) "
                             "or (3, H, W) RGB (a one-channel image is a mask: map it as \"wire\")", "mapping.image")


def _vector(a: np.ndarray, f: Field, name: str, member: str, n: int) -> np.ndarray:
    """(N, n) float32 from (N,), (N, 1) or (N, k) numbers, the mapped entries."""
    if a.dtype.kind not in "fiu":
        raise DatasetFormatError(member, f"{f.key!r} holds {a.dtype}; \"{name}\" needs numbers", f"mapping.{name}")
    a = a.reshape(len(a), -1)
    index = f.index or tuple(range(n))
    if len(index) != n or max(index) >= a.shape[1]:
        raise MappingError(name, f"{f.key!r} has {a.shape[1]} entries a row; \"{name}\" takes {n}: "
                           f"{{\"key\": {f.key!r}, \"index\": [{', '.join(str(i) for i in range(n))}]}}")
    with np.errstate(over="ignore", invalid="ignore"):
        out = a[:, list(index)].astype(np.float32)
    if not np.isfinite(out).all():
        raise DatasetFormatError(member, f"{f.key!r}: NaN or infinity in \"{name}\"", f"mapping.{name}")
    return out


# ------------------------------------------------------------------------------------- episodes
@dataclass
class Raw:
    """One episode as read from the other dataset, before it becomes ours (arrays by mapping key)."""

    index: int
    observations: dict[str, np.ndarray]  # "wire" | "vessel" | "image" -> (N, ...) with N observations
    actions: np.ndarray  # (N - 1,) integers
    rewards: np.ndarray | None  # (N - 1,)
    tip: np.ndarray | None  # (N, ...) numbers
    torque: np.ndarray | None  # (N, ...) numbers
    terminated: bool
    truncated: bool


class Builder:
    """Turns :class:`Raw` episodes into casog episodes on one phantom, under one mapping."""

    def __init__(self, mapping: Mapping, phantom: Phantom, fmt: str, member: str):
        from casog.demos.volunteers import Eye

        self.mapping, self.phantom, self.fmt, self.member = mapping, phantom, fmt, member
        self.eye = Eye(phantom)

    def masks(self, raw: Raw) -> np.ndarray:
        """(N, H, W) bool wire masks (the mapped ones, or the wire found in the camera frames)."""
        from casog.sim.preprocess import iou, preprocess

        m, hw, where = self.mapping, self.phantom.shape, f"episode {raw.index}"
        if m.image is not None:
            frames = _frames(raw.observations["image"], m.image, self.member)
            pairs = [preprocess(np.ascontiguousarray(fr), size=hw) for fr in frames]
            wire = np.stack([w for _, w in pairs])
            vessel = pairs[0][0]
        else:
            wire = _to_mask(_plane(raw.observations["wire"], hw, m.wire, "wire", self.member))
            vessel = None
            if m.vessel is not None:
                vessel = _to_mask(_plane(raw.observations["vessel"][:1], hw, m.vessel, "vessel", self.member))[0]
        if vessel is not None:
            overlap = iou(vessel, self.phantom.vessel_mask)
            if overlap < VESSEL_MIN_IOU:
                raise DatasetFormatError(self.member, f"{where}: the dataset's vessels overlap phantom "
                                         f"{self.phantom.id!r}'s by {overlap:.0%} (IoU, at least "
                                         f"{VESSEL_MIN_IOU:.0%} expected): is \"phantom\" the right one?",
                                         "mapping.phantom")
        return wire

    def episode(self, raw: Raw) -> Episode:
        from casog.sim.physics import track_rewards

        m, ph, where = self.mapping, self.phantom, f"episode {raw.index}"
        wire = self.masks(raw)
        n = len(wire)
        t = n - 1
        if not 1 <= t <= MAX_STEPS:
            raise DatasetFormatError(self.member, f"{where}: {n} observations; an episode needs 2 to {MAX_STEPS + 1}",
                                     "episodes")
        actions = np.asarray(raw.actions).reshape(-1)[:t]
        if len(actions) != t:
            raise DatasetFormatError(self.member, f"{where}: {len(actions)} actions for {n} observations", "action")
        if m.actions is not None:
            unknown = sorted(set(np.unique(actions).tolist()) - set(m.actions))[:5]
            if unknown:
                raise MappingError("actions", f"{where}: dataset action values {unknown} are not in the table")
            actions = np.array([m.actions[int(a)] for a in actions], dtype=np.int64)
        elif len(actions) and (actions.min() < 0 or actions.max() >= N_ACTIONS):
            raise MappingError("actions", f"{where}: action values {int(actions.min())}..{int(actions.max())} are not "
                               f"casog's; give the table, {{\"<dataset value>\": \"<casog action>\"}}; {ACTION_HELP}")
        actions = actions.astype(np.int64)
        if raw.tip is not None:
            tip = _vector(raw.tip[:n], m.tip, "tip", self.member, 2)
            tip_source = "dataset"
        else:
            tip = np.array([ph.nodes[self.eye.tip(w)] for w in wire], dtype=np.float32).reshape(n, 2)
            tip_source = "wire mask"
        torque = (_vector(raw.torque[:n], m.torque, "torque", self.member, 1)[:, 0] if raw.torque is not None
                  else np.zeros(n, np.float32))
        if len(tip) != n or len(torque) != n:
            raise DatasetFormatError(self.member, f"{where}: {len(tip)} tips and {len(torque)} torques for {n} "
                                     "observations", "mapping.tip")
        if torque.min(initial=0) < 0:
            raise DatasetFormatError(self.member, f"{where}: negative torque", "mapping.torque")
        outcome = m.outcome or self._outcome(raw, tip, torque)
        tracked, on_path = track_rewards(ph, tip, torque, outcome)
        if isinstance(m.reward, float):
            rewards, reward_source = np.full(t, m.reward, np.float32), "constant"
        elif raw.rewards is not None:
            r = np.asarray(raw.rewards).reshape(-1)[:t]
            if r.dtype.kind not in "fiu" or len(r) != t:
                raise DatasetFormatError(self.member, f"{where}: rewards {r.dtype} {r.shape}, expected {t} numbers",
                                         "mapping.reward")
            rewards, reward_source = r.astype(np.float32), "dataset"
        else:
            rewards, reward_source = tracked, "tip track"
        meta = {"operator_id": m.operator_id or f"outside-{self.fmt}", "phantom_id": ph.id, "outcome": outcome,
                "source": {"format": self.fmt, "episode": raw.index}, "rewards": reward_source, "tip": tip_source}
        # the episode file's rules (tips inside the image, finite rewards, ...), before anything is written
        return check_episode(Episode(wire=wire, actions=actions, rewards=rewards, tip=tip, torque=torque,
                                     on_path=on_path, terminated=raw.terminated,
                                     truncated=raw.truncated and not raw.terminated, meta=meta), where)

    def _outcome(self, raw: Raw, tip: np.ndarray, torque: np.ndarray) -> str:
        """What the flags and the last tip say: success at the target, torque over the limit, else exit."""
        from casog.sim.physics import SimParams

        params = SimParams()
        if raw.terminated:
            gx, gy = self.phantom.target
            if math.hypot(float(tip[-1, 0]) - gx, float(tip[-1, 1]) - gy) <= params.success_radius_px:
                return "success"
            return "torque" if torque[-1] > params.torque_limit else "exit"
        return "truncated" if raw.truncated else "stopped"


def _need_observation(m: Mapping, available: list[str], fmt: str) -> None:
    if m.wire is None and m.image is None:
        raise MappingError("wire", "missing: name the guidewire mask (\"wire\": \"<key>\") or camera frames "
                           f"(\"image\": \"<key>\"); the dataset has {', '.join(available[:20]) or 'no keys'}")


# ------------------------------------------------------------------------------------- Minari
def _minari_space(member: str, text: object, what: str) -> dict:
    try:
        space = json.loads(text) if isinstance(text, str) else None
    except ValueError:
        space = None
    if not isinstance(space, dict):
        raise DatasetFormatError(member, f"{what} is not a serialised space", what)
    return space


def _sub(space: dict, path: list[str]) -> dict | None:
    for p in path:
        if space.get("type") != "Dict" or not isinstance(space.get("subspaces"), dict):
            return None
        space = space["subspaces"].get(p)
        if not isinstance(space, dict):
            return None
    return space


def _space_keys(space: dict, prefix: str = "observations") -> list[str]:
    if space.get("type") == "Dict" and isinstance(space.get("subspaces"), dict):
        return [k for name, s in space["subspaces"].items() if isinstance(s, dict)
                for k in _space_keys(s, f"{prefix}/{name}")]
    return [prefix]


def read_minari_outside(src: str | os.PathLike, mapping: Mapping, phantoms: Callable[[str], Phantom | None],
                        dataset_id: str | None = None, limits: ReadLimits | None = None) -> Dataset:
    """A Minari dataset (HDF5) read through ``mapping``: metadata first, then h5py's declared shapes,
    then the mapped datasets of each episode (nothing else is read)."""
    import h5py

    from casog.data.interchange.minari import HDF5_FILTERS, find_data_path

    limits = limits or ReadLimits()
    src = Path(src)
    path = find_data_path(src, dataset_id)
    meta_member = relative(path / "metadata.json", src)
    meta = read_json(path / "metadata.json", src)
    total = meta.get("total_episodes")
    if not isinstance(total, int) or isinstance(total, bool) or total < 0:
        raise DatasetFormatError(meta_member, f"total_episodes is {str(total)[:40]!r}, not a count", "total_episodes")
    limits.episodes(meta_member, total, "total_episodes")
    if meta.get("data_format", "hdf5") != "hdf5":
        raise DatasetFormatError(meta_member, f"data_format {str(meta.get('data_format'))[:40]!r}: only hdf5 is read",
                                 "data_format")
    obs_space = _minari_space(meta_member, meta.get("observation_space"), "observation_space")
    act_space = _minari_space(meta_member, meta.get("action_space"), "action_space")
    jpeg = bool(meta.get("jpeg_encoding", True))
    m = replace(mapping, action=mapping.action or Field("actions"))
    _need_observation(m, _space_keys(obs_space), "minari")
    if act_space.get("type") not in ("Discrete", "Box") or (act_space.get("type") == "Box" and str(
            act_space.get("dtype", "")).startswith("float")):
        raise DatasetFormatError(meta_member, f"action_space is {act_space.get('type')} "
                                 f"{act_space.get('dtype', '')}; {ACTION_HELP}: a continuous action cannot be mapped",
                                 "action_space")
    phantom = resolve_phantom(src, m.phantom, phantoms)

    obs_fields = {name: f for name, f in (("wire", m.wire), ("vessel", m.vessel), ("image", m.image)) if f}
    spaces = {}
    for name, f in obs_fields.items():
        parts = f.key.split("/")
        if parts[0] != "observations":
            raise MappingError(name, f"{f.key!r}: Minari observations are \"observations\" or \"observations/<key>\" "
                               f"(a Dict space); this dataset has {', '.join(_space_keys(obs_space))}")
        sp = _sub(obs_space, parts[1:])
        if sp is None or sp.get("type") != "Box" or not isinstance(sp.get("shape"), list):
            raise MappingError(name, f"{f.key!r} is not a Box observation of this dataset; it has "
                               f"{', '.join(_space_keys(obs_space))}")
        shape = sp["shape"]
        if not 2 <= len(shape) <= 3 or not all(isinstance(v, int) and 1 <= v for v in shape):
            raise DatasetFormatError(meta_member, f"{f.key}: shape {shape}; images are (H, W), (H, W, C) or (C, H, W)",
                                     f"mapping.{name}")
        image_shape(meta_member, sorted(shape)[-2:], f"{f.key}.shape")
        if max(shape) > 2048:
            raise DatasetTooLarge(meta_member, f"{f.key}: shape {shape}, a side over 2048", f"mapping.{name}")
        spaces[name] = sp
    hdf5 = path / "main_data.hdf5"
    member = relative(hdf5, src)
    if not hdf5.is_file():
        raise DatasetFormatError(member, "missing")
    scalar_keys = {"action": m.action.key, **({"reward": m.reward.key} if isinstance(m.reward, Field) else {}),
                   **({"tip": m.tip.key} if m.tip else {}), **({"torque": m.torque.key} if m.torque else {})}
    try:
        f = h5py.File(hdf5, "r")
    except OSError:
        raise DatasetFormatError(member, "not a readable HDF5 file") from None
    episodes = []
    with f:
        names = sorted(f.keys(), key=lambda s: (len(s), s))
        limits.episodes(member, len(names), "episodes")
        # every size from h5py's metadata first, for every episode, before one value is read
        plan, total_bytes = [], 0
        for name in names:
            group = f.get(name)
            if not isinstance(group, h5py.Group):
                raise DatasetFormatError(member, f"{name[:80]!r} is not an episode group")
            got: dict[str, Any] = {}
            for what, key in [*((k, v.key) for k, v in obs_fields.items()), *scalar_keys.items(),
                              ("terminations", "terminations"), ("truncations", "truncations"),
                              *((("rewards", "rewards"),) if m.reward is None else ())]:
                ds = group.get(key)
                if not isinstance(ds, h5py.Dataset):
                    if what == "rewards":
                        continue
                    field = f"mapping.{what}" if what in MAPPING_KEYS else what
                    raise DatasetFormatError(member, f"{name}/{key}: missing (mapping key \"{what}\")"
                                             if field.startswith("mapping") else f"{name}/{key}: missing", field)
                if ds.compression not in HDF5_FILTERS:
                    raise DatasetFormatError(member, f"{name}/{key}: compression {ds.compression!r}", key)
                if not ds.shape or ds.shape[0] > MAX_STEPS + 1:
                    raise DatasetFormatError(member, f"{name}/{key}: shape {ds.shape}; at most {MAX_STEPS + 1} "
                                             "entries", key)
                vlen = h5py.check_vlen_dtype(ds.dtype)
                if what in spaces:
                    sp = spaces[what]
                    if vlen is not None:  # Minari's JPEG: one encoded image an entry
                        if not jpeg:
                            raise DatasetFormatError(member, f"{name}/{key}: variable-length data", key)
                        total_bytes += ds.id.get_storage_size() + decoded_bytes((ds.shape[0], *sp["shape"]))
                    else:
                        if tuple(ds.shape[1:]) != tuple(sp["shape"]):
                            raise DatasetFormatError(member, f"{name}/{key}: shape {ds.shape}, the space says "
                                                     f"{sp['shape']}", f"mapping.{what}")
                        total_bytes += decoded_bytes(ds.shape, itemsize=ds.dtype.itemsize)
                else:
                    if vlen is not None or ds.dtype.kind not in "biuf" or len(ds.shape) > 2:
                        raise DatasetFormatError(member, f"{name}/{key}: {ds.dtype} {ds.shape}; numbers expected",
                                                 key)
                    if what == "action" and ds.dtype.kind not in "iu":
                        raise DatasetFormatError(member, f"{name}/{key}: {ds.dtype}; actions must be integers "
                                                 f"(indices into an action table: {ACTION_HELP}), never cast",
                                                 "mapping.action")
                    if what == "action" and len(ds.shape) == 2 and ds.shape[1] != 1:
                        raise DatasetFormatError(member, f"{name}/{key}: shape {ds.shape}; one discrete action a "
                                                 "step expected", "mapping.action")
                    total_bytes += decoded_bytes(ds.shape, itemsize=ds.dtype.itemsize)
                limits.bytes(member, total_bytes, f"{name}/{key}: the mapped datasets unpack to more", key)
                got[what] = ds
            plan.append((name, got))
        for i, (name, got) in enumerate(plan):
            obs = {}
            for what, ds in got.items():
                if what not in spaces:
                    continue
                sp = spaces[what]
                if h5py.check_vlen_dtype(ds.dtype) is not None:
                    shape = tuple(sp["shape"])
                    obs[what] = np.stack([decode_image(bytes(b), f"{name}/{ds.name} {k}", member, f"mapping.{what}",
                                                       shape) for k, b in enumerate(ds[()])])
                else:
                    obs[what] = ds[()]
            n_obs = {len(v) for v in obs.values()}
            term, trunc = got["terminations"][()].astype(bool), got["truncations"][()].astype(bool)
            episodes.append(Raw(
                index=i, observations=obs, actions=got["action"][()],
                rewards=got["reward"][()] if "reward" in got else got["rewards"][()] if "rewards" in got else None,
                tip=got["tip"][()] if "tip" in got else None, torque=got["torque"][()] if "torque" in got else None,
                terminated=bool(term[-1]) if len(term) else False, truncated=bool(trunc[-1]) if len(trunc) else False))
            if len(n_obs) != 1:
                raise DatasetFormatError(member, f"{name}: the mapped observations differ in length", "observations")
    builder = Builder(m, phantom, "minari", member)
    built = [builder.episode(r) for r in episodes]
    return Dataset(built, {phantom.id: phantom}, [Path(f"{n}.npz") for n in names])


# ------------------------------------------------------------------------------------- LeRobot
def _read(path_in_schema: str, columns: list[str]) -> bool:
    """Whether a parquet leaf column (``observation.images.top.bytes``, ``action``,
    ``observation.state.list.element``) belongs to one of the columns read."""
    return any(path_in_schema == c or path_in_schema.startswith(c + ".") for c in columns)


def read_lerobot_outside(src: str | os.PathLike, mapping: Mapping, phantoms: Callable[[str], Phantom | None],
                         limits: ReadLimits | None = None) -> Dataset:
    """A LeRobotDataset v3 folder read through ``mapping``: ``info.json`` first, the parquet footers,
    then only the mapped columns (images embedded as PNG or JPEG; videos are not read)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from casog.data.interchange.lerobot import INFO, _declared_bytes, _parquet_files, read_info

    limits = limits or ReadLimits()
    src = Path(src)
    info_name = INFO
    info, total, feats = read_info(src, limits)
    m = replace(mapping, action=mapping.action or Field("action"),
                reward=mapping.reward if mapping.reward is not None else
                Field("next.reward") if "next.reward" in feats else "tip")
    _need_observation(m, sorted(feats), "lerobot")

    def feature(name: str, f: Field) -> dict:
        ft = feats.get(f.key)
        if not isinstance(ft, dict):
            raise MappingError(name, f"{f.key!r} is not a feature of this dataset; it has {', '.join(sorted(feats)[:30])}")
        return ft

    obs_fields = {name: f for name, f in (("wire", m.wire), ("vessel", m.vessel), ("image", m.image)) if f}
    shapes = {}
    for name, f in obs_fields.items():
        ft = feature(name, f)
        if ft.get("dtype") == "video":
            raise DatasetFormatError(info_name, f"{f.key!r} is a video feature; videos are lossy and are not read: "
                                     "write the frames as an image feature (LeRobotDataset.create(..., "
                                     "use_videos=False))", f"mapping.{name}")
        if ft.get("dtype") != "image":
            raise DatasetFormatError(info_name, f"{f.key!r} is {ft.get('dtype')!r}; \"{name}\" needs an image "
                                     "feature", f"mapping.{name}")
        h, w = image_shape(info_name, ft.get("shape"), f"features.{f.key}.shape")
        shape = ft["shape"]
        c = shape[2] if len(shape) == 3 and isinstance(shape[2], int) else 1
        if c not in (1, 3, 4):
            raise DatasetFormatError(info_name, f"{f.key!r}: {c} channels", f"mapping.{name}")
        shapes[name] = (h, w, 3 if c != 1 else 1)
    act = feature("action", m.action)
    if str(act.get("dtype")) not in ("int64", "int32", "int16", "int8", "uint8"):
        raise DatasetFormatError(info_name, f"{m.action.key!r} is {act.get('dtype')} {act.get('shape')}; "
                                 f"{ACTION_HELP}: a continuous or non-integer action cannot be mapped (map an "
                                 "integer feature as \"action\")", "mapping.action")
    if list(act.get("shape", [1])) not in ([1], []):
        raise DatasetFormatError(info_name, f"{m.action.key!r} has shape {act.get('shape')}; one discrete action a "
                                 "step expected", "mapping.action")
    vec_fields = {name: f for name, f in (("tip", m.tip), ("torque", m.torque),
                                          ("reward", m.reward if isinstance(m.reward, Field) else None)) if f}
    for name, f in vec_fields.items():
        if str(feature(name, f).get("dtype")) in ("image", "video", "string", "bool"):
            raise DatasetFormatError(info_name, f"{f.key!r} is {feats[f.key].get('dtype')}; \"{name}\" needs numbers",
                                     f"mapping.{name}")
    phantom = resolve_phantom(src, m.phantom, phantoms)

    episode_files = _parquet_files(pq, src, "meta/episodes")
    n_episodes = sum(f.metadata.num_rows for _, f in episode_files)
    limits.episodes(episode_files[0][0], n_episodes, "episodes")
    data_files = _parquet_files(pq, src, "data")
    n_frames = sum(f.metadata.num_rows for _, f in data_files)
    columns = sorted({f.key for f in [*obs_fields.values(), m.action, *vec_fields.values()]}
                     | {"episode_index", "frame_index"} | ({"next.done"} if "next.done" in feats else set())
                     | ({"next.truncated"} if "next.truncated" in feats else set()))
    declared = 0
    for member, f in data_files:
        md = f.metadata
        for g in range(md.num_row_groups):
            rg = md.row_group(g)
            declared += sum(max(0, rg.column(j).total_uncompressed_size) for j in range(rg.num_columns)
                            if _read(rg.column(j).path_in_schema, columns))
        limits.bytes(member, declared, "the mapped columns unpack to more (row groups' uncompressed sizes)")
    declared += sum(_declared_bytes(f) for _, f in episode_files)
    images = sum(decoded_bytes((n_frames, *s)) for s in shapes.values())
    limits.bytes(data_files[0][0], declared + images, f"{n_frames} frames of "
                 f"{', '.join('x'.join(map(str, s)) for s in shapes.values())} decoded, with the parquet files")
    t = pa.types
    for member, f in data_files:
        schema = f.schema_arrow
        for col in columns:
            if col not in schema.names:
                raise DatasetFormatError(member, f"column {col!r} missing", col)
        for col in ("episode_index", "frame_index", m.action.key):
            typ = schema.field(col).type
            if t.is_fixed_size_list(typ) or t.is_list(typ):
                typ = typ.value_type
            if not t.is_integer(typ):
                raise DatasetFormatError(member, f"column {col!r} is {typ}; it must hold integers", col)
        for col in ("next.done", "next.truncated"):
            if col in columns and not t.is_boolean(schema.field(col).type):
                raise DatasetFormatError(member, f"column {col!r} is {schema.field(col).type}; booleans expected", col)
        for name, fl in obs_fields.items():
            typ = schema.field(fl.key).type
            if not (t.is_struct(typ) and typ.get_field_index("bytes") >= 0):
                raise DatasetFormatError(member, f"column {fl.key!r} is {typ}; images ({{bytes, path}}) expected",
                                         f"mapping.{name}")
    data = pa.concat_tables([f.read(columns=columns) for _, f in data_files], promote_options="default")
    data_member = data_files[0][0] if len(data_files) == 1 else "data"
    ep_index = data.column("episode_index").to_numpy()
    frame_index = data.column("frame_index").to_numpy()
    order = np.lexsort((frame_index, ep_index))
    ep_sorted = ep_index[order]
    builder = Builder(m, phantom, "lerobot", data_member)
    built, names = [], []
    for e in np.unique(ep_index):
        lo, hi = np.searchsorted(ep_sorted, [e, e + 1])
        idx = order[lo:hi]
        n = len(idx)
        if not np.array_equal(frame_index[idx], np.arange(n)):
            raise DatasetFormatError(data_member, f"episode {e}: frame_index is not 0..{n - 1}", "frame_index")
        rows = data.take(pa.array(idx))
        obs = {}
        for name, fl in obs_fields.items():
            shape = shapes[name] if shapes[name][2] != 1 else shapes[name][:2]
            obs[name] = np.stack([decode_image(d["bytes"] if d else None, f"episode {e}: {fl.key} {k}", data_member,
                                               f"mapping.{name}", shape)
                                  for k, d in enumerate(rows.column(fl.key).to_pylist())])

        def column(f: Field | None, rows=rows) -> np.ndarray | None:
            if f is None:
                return None
            return np.asarray(rows.column(f.key).to_pylist())

        done = column(Field("next.done")) if "next.done" in columns else np.zeros(n, bool)
        trunc = column(Field("next.truncated")) if "next.truncated" in columns else np.zeros(n, bool)
        rewards = column(m.reward) if isinstance(m.reward, Field) else None
        if rewards is not None:
            rewards = _vector(rewards, m.reward, "reward", data_member, 1)[:, 0]
        built.append(builder.episode(Raw(
            index=int(e), observations=obs, actions=column(m.action).reshape(-1)[: n - 1], rewards=rewards,
            tip=column(m.tip), torque=column(m.torque), terminated=bool(np.asarray(done).reshape(-1)[-1]),
            truncated=bool(np.asarray(trunc).reshape(-1)[-1]))))
        names.append(f"episode_{int(e):06d}.npz")
    if len(built) != total:
        raise DatasetFormatError(data_member, f"{len(built)} episodes in the data, info.json says {total}", "episodes")
    return Dataset(built, {phantom.id: phantom}, [Path(n) for n in names])
