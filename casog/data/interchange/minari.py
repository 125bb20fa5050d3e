"""Minari datasets, written with minari's own ``create_dataset_from_buffers`` and read with
``MinariDataset``.

An episode maps onto Minari's one to one (gymnasium's convention is ours):

| Minari | shape | casog |
|---|---|---|
| ``observations`` | (T+1, 2, H, W) uint8 | the env's observation: channel 0 the vessel mask, 1 the wire mask |
| ``actions`` | (T,) int64 | ``actions`` (``Discrete(10)``) |
| ``rewards`` | (T,) float32 | ``rewards``: ``rewards[t]`` is the reward of ``actions[t]`` |
| ``terminations`` / ``truncations`` | (T,) bool | ``terminated`` / ``truncated`` on the last step |
| ``infos["tip"|"torque"|"on_path"]`` | (T+1, …) | ``tip``, ``torque``, ``on_path`` |
| episode metadata ``seed`` | | ``meta["seed"]`` (the env seed of the delivery) |
| episode metadata ``casog_meta``, ``casog_name`` | | ``meta`` (JSON) and the episode's file name |
| dataset metadata ``casog`` | | the phantoms (graph JSON, vessel mask PNG in base64) |

The env spec stored is ``casog/GuidewireDelivery-v0``'s own when every episode ran on the default
phantom, so ``recover_environment()`` gives our env; a dataset on another phantom is written without
an env spec (the env takes a ``Phantom`` object, which a JSON env spec cannot carry).

Minari JPEG-encodes (lossy) observations of an "image space" (uint8 Box 0–255 of 2–3 dimensions);
ours is Box(0, 1) of 3, which it stores as raw uint8, and ``jpeg_encoding=False`` says so explicitly.
"""

from __future__ import annotations

import base64
import contextlib
import functools
import json
import os
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np

import casog
from casog.data.dataset import Dataset
from casog.data.episode import Episode
from casog.data.interchange import (
    MAPPING_HINT,
    MAX_PHANTOMS,
    DatasetFormatError,
    DatasetTooLarge,
    ReadLimits,
    decoded_bytes,
    image_shape,
    mask_to_png,
    png_to_mask,
    read_json,
    relative,
    unique_stems,
)
from casog.sim import ENV_ID, N_ACTIONS, Phantom

DATASET_ID = "casog/guidewire/demos-v0"
FORMAT_VERSION = 1
BATCH = 16  # episodes handed to minari at a time (observations are 2·H·W bytes a step unpacked)

DESCRIPTION = (
    "Guidewire-delivery episodes exported by casog (simulator casog/GuidewireDelivery-v0). "
    "observations[t] is o_t, the env's (2, H, W) uint8 observation (channel 0 vessel mask, channel 1 "
    "guidewire mask, values 0/1, stored losslessly); observations[T] is the last one, after the last "
    "action. rewards[t] is r_t, the reward of actions[t]. infos hold tip (x, y px), torque and on_path "
    "for every observation. Episode metadata casog_meta is the episode's casog metadata (JSON: "
    "operator, phantom, outcome, seed); dataset metadata 'casog' holds the phantoms. "
    "Import back with `casog import --format minari`."
)


@contextlib.contextmanager
def _datasets_root(root: Path) -> Iterator[None]:
    """minari finds its datasets under $MINARI_DATASETS_PATH; point it at ``root`` for one call."""
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


@functools.cache
def _default_phantom() -> Phantom:
    return Phantom.default()


def _is_default(ph: Phantom) -> bool:
    d = _default_phantom()
    return ph.to_json() == d.to_json() and np.array_equal(ph.vessel_mask, d.vessel_mask)


def _buffer(ep: Episode, vessel: np.ndarray, index: int):
    from minari.data_collector import EpisodeBuffer

    n = ep.wire.shape[0]
    obs = np.empty((n, 2, *ep.image_shape), dtype=np.uint8)  # (T+1, 2, H, W), the env's layout
    obs[:, 0] = vessel
    obs[:, 1] = ep.wire
    last = np.arange(ep.length) == ep.length - 1
    seed = ep.meta.get("seed")
    return EpisodeBuffer(
        id=index,
        seed=seed if isinstance(seed, int) and not isinstance(seed, bool) else None,
        observations=obs,
        actions=ep.actions.astype(np.int64),
        rewards=ep.rewards.astype(np.float32),
        terminations=last & bool(ep.terminated),
        truncations=last & bool(ep.truncated),
        infos={"tip": ep.tip.astype(np.float32), "torque": ep.torque.astype(np.float32),
               "on_path": ep.on_path.astype(bool)},
    )


def write_minari(dataset: Dataset, out: str | os.PathLike, dataset_id: str = DATASET_ID,
                 data_format: str = "hdf5") -> Path:
    """Write ``dataset`` as the Minari dataset ``dataset_id`` under the datasets root ``out``; returns
    ``out/<dataset_id>``. Load it with ``MINARI_DATASETS_PATH=out`` and ``minari.load_dataset(dataset_id)``."""
    import gymnasium as gym
    import minari

    out = Path(out).absolute()
    shapes = {ep.image_shape for ep in dataset.episodes}
    if len(shapes) != 1:
        raise ValueError(f"Minari needs one observation space per dataset; episodes have {sorted(shapes)}")
    h, w = shapes.pop()
    used = {ep.meta["phantom_id"] for ep in dataset.episodes}
    default = len(used) == 1 and _is_default(dataset.phantoms[next(iter(used))])
    env_kw = ({"env": ENV_ID} if default else
              {"observation_space": gym.spaces.Box(0, 1, (2, h, w), np.uint8),
               "action_space": gym.spaces.Discrete(N_ACTIONS)})
    if not default:
        warnings.warn("episodes not on the default phantom: the Minari dataset gets no env spec "
                      "(recover_environment() will not work)", stacklevel=2)
    stems = [p.stem for p in dataset.paths]
    vessel = {pid: dataset.phantoms[pid].vessel_mask for pid in used}
    batches = [range(i, min(i + BATCH, len(dataset.episodes))) for i in range(0, len(dataset.episodes), BATCH)]
    out.mkdir(parents=True, exist_ok=True)
    with _datasets_root(out), warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=UserWarning, module="minari")
        ds = None
        for b in batches:
            buf = [_buffer(dataset.episodes[i], vessel[dataset.episodes[i].meta["phantom_id"]], i) for i in b]
            if ds is None:
                ds = minari.create_dataset_from_buffers(
                    dataset_id, buf, algorithm_name="human and scripted demonstrations (casog)",
                    author="casog", description=DESCRIPTION, data_format=data_format,
                    requirements=[f"casog>={casog.__version__}"], jpeg_encoding=False, **env_kw)
            else:
                ds.update_dataset_from_buffer(buf)
        ds.storage.update_metadata({"casog": {
            "format_version": FORMAT_VERSION,
            "phantoms": [{"json": ph.to_json(), "vessel_png_base64": base64.b64encode(mask_to_png(ph.vessel_mask)).decode()}
                         for ph in dataset.phantoms.values()],
        }})
        ds.storage.update_episode_metadata(
            [{"casog_name": stems[i], "casog_meta": json.dumps(ep.meta, sort_keys=True)}
             for i, ep in enumerate(dataset.episodes)],
            range(len(dataset.episodes)))
    return out / dataset_id


def find_data_path(src: str | os.PathLike, dataset_id: str | None = None) -> Path:
    """The folder holding ``metadata.json``: ``src`` itself, ``src/data``, ``src/<dataset_id>/data``, or
    the only dataset under the datasets root ``src``."""
    src = Path(src)
    for p in ([src / dataset_id / "data"] if dataset_id else []) + [src / "data", src]:
        if (p / "metadata.json").exists():
            return p
    found = sorted(p.parent for p in src.glob("**/data/metadata.json"))
    if len(found) != 1:
        raise FileNotFoundError(f"{src}: {'no Minari dataset' if not found else 'several Minari datasets'} "
                                f"found{' (pass dataset_id)' if found else ''}")
    return found[0]


MAX_ITEMS_PER_EPISODE = 64  # an episode group holds 8 datasets (observations, actions, ..., infos/*)
HDF5_FILTERS = (None, "gzip", "lzf")


def _check_metadata(path: Path, root: Path, limits: ReadLimits) -> None:
    """``metadata.json``: the episode count first, then the data format and the observations' image size."""
    member = relative(path / "metadata.json", root)
    meta = read_json(path / "metadata.json", root)
    total = meta.get("total_episodes")
    if not isinstance(total, int) or isinstance(total, bool) or total < 0:
        raise DatasetFormatError(member, f"total_episodes is {str(total)[:40]!r}, not a count", "total_episodes")
    limits.episodes(member, total, "total_episodes")
    if meta.get("data_format", "hdf5") != "hdf5":
        raise DatasetFormatError(member, f"data_format {str(meta.get('data_format'))[:40]!r}: only hdf5 is read",
                                 "data_format")
    space = meta.get("observation_space")
    try:
        shape = json.loads(space).get("shape") if isinstance(space, str) else None
    except (ValueError, AttributeError):
        shape = None
    if not isinstance(shape, list) or len(shape) != 3 or shape[0] != 2:
        raise DatasetFormatError(member, f"observation_space shape {str(shape)[:60]}, expected [2, H, W] (a casog "
                                 f"export); {MAPPING_HINT}", "mapping")
    image_shape(member, shape[1:], "observation_space.shape")


def _check_hdf5(path: Path, root: Path, limits: ReadLimits) -> None:
    """``main_data.hdf5`` from h5py's metadata alone, nothing read: the episode groups' count, every
    dataset's compression and declared size (shape x item size, summed), the observations' image sides
    and the dtypes (actions integers, rewards numbers)."""
    import h5py

    member = relative(path, root)
    try:
        f = h5py.File(path, "r")
    except OSError:
        raise DatasetFormatError(member, "not a readable HDF5 file") from None
    with f:
        names = list(f.keys())
        limits.episodes(member, len(names), "episodes")
        total = 0
        for name in names:
            group = f.get(name)
            if not isinstance(group, h5py.Group):
                raise DatasetFormatError(member, f"{name[:80]!r} is not an episode group")
            items: list[tuple[str, h5py.Dataset]] = []

            def visit(key: str, obj, items=items, name=name) -> None:
                if len(items) >= MAX_ITEMS_PER_EPISODE:
                    raise DatasetFormatError(member, f"{name}: more than {MAX_ITEMS_PER_EPISODE} datasets")
                if isinstance(obj, h5py.Dataset):
                    items.append((key, obj))

            group.visititems(visit)
            for key, ds in items:
                where = f"{name}/{key}"
                if ds.compression not in HDF5_FILTERS:
                    raise DatasetFormatError(member, f"{where}: compression {ds.compression!r}; "
                                             f"{', '.join(str(c) for c in HDF5_FILTERS[1:])} or none are read", key)
                total += decoded_bytes(ds.shape, itemsize=ds.dtype.itemsize)
                limits.bytes(member, total, f"{where} declares {ds.shape} of {ds.dtype}: the datasets unpack to more",
                             key)
            by_key = dict(items)
            obs, actions, rewards = by_key.get("observations"), by_key.get("actions"), by_key.get("rewards")
            if obs is None or actions is None or rewards is None:
                raise DatasetFormatError(member, f"{name}: observations, actions and rewards expected")
            if len(obs.shape) != 4 or obs.shape[1] != 2:
                raise DatasetFormatError(member, f"{name}/observations: shape {obs.shape}, expected (T+1, 2, H, W)",
                                         "observations")
            image_shape(member, list(obs.shape[2:]), f"{name}/observations")
            if obs.dtype != np.uint8:
                raise DatasetFormatError(member, f"{name}/observations: {obs.dtype}, expected uint8", "observations")
            if actions.dtype.kind not in "iu":
                raise DatasetFormatError(member, f"{name}/actions: {actions.dtype}; actions are integers (indices "
                                         "into the action table)", "actions")
            if rewards.dtype.kind not in "fiu":
                raise DatasetFormatError(member, f"{name}/rewards: {rewards.dtype}; rewards are numbers", "rewards")


def read_minari(src: str | os.PathLike, dataset_id: str | None = None, limits: ReadLimits | None = None) -> Dataset:
    """Read a Minari dataset written by :func:`write_minari` back into episodes. With ``limits``, the
    episode count (``metadata.json``, then the HDF5 file's groups) and every declared size are checked
    from metadata before minari reads an episode."""
    import minari

    limits = limits or ReadLimits()
    src = Path(src)
    path = find_data_path(src, dataset_id)
    _check_metadata(path, src, limits)
    hdf5 = path / "main_data.hdf5"
    if not hdf5.is_file():
        raise DatasetFormatError(relative(hdf5, src), "missing")
    _check_hdf5(hdf5, src, limits)
    member = relative(hdf5, src)
    meta_member = relative(path / "metadata.json", src)
    ds = minari.MinariDataset(path)
    info = ds.storage.metadata.get("casog")
    if not isinstance(info, dict) or not isinstance(info.get("phantoms"), list):
        raise DatasetFormatError(meta_member, f"no 'casog' metadata (phantoms): not a casog export; {MAPPING_HINT}",
                                 "mapping")
    if len(info["phantoms"]) > MAX_PHANTOMS:
        raise DatasetTooLarge(meta_member, f"{len(info['phantoms'])} phantoms, more than {MAX_PHANTOMS}", "casog")
    phantoms = {}
    for rec in info["phantoms"]:
        shape = image_shape(meta_member, rec["json"].get("shape"), "casog.phantoms.shape")
        mask = png_to_mask(base64.b64decode(rec["vessel_png_base64"]), shape, "phantom vessel mask", meta_member,
                           "casog.phantoms")
        ph = Phantom.from_json(rec["json"], mask)
        phantoms[ph.id] = ph
    metas = list(ds.storage.get_episode_metadata(ds.episode_indices))
    episodes, names = [], []
    for i, (e, m) in enumerate(zip(ds.iterate_episodes(), metas, strict=True)):
        where = f"episode {i}"
        meta = json.loads(m["casog_meta"]) if "casog_meta" in m else {}
        obs = np.asarray(e.observations)
        t = len(e.rewards)
        if obs.ndim != 4 or obs.shape[:2] != (t + 1, 2) or obs.dtype != np.uint8 or obs.max(initial=0) > 1:
            raise DatasetFormatError(member, f"{where}: observations {obs.dtype} {obs.shape}, expected uint8 0/1 "
                                     f"{(t + 1, 2, '…')}", "observations")
        ph = phantoms.get(meta.get("phantom_id"))
        if ph is not None and not np.array_equal(obs[:, 0].astype(bool), np.broadcast_to(ph.vessel_mask, obs[:, 0].shape)):
            raise DatasetFormatError(member, f"{where}: observation channel 0 differs from phantom {ph.id!r}'s vessel "
                                     "mask", "observations")
        term = np.asarray(e.terminations, dtype=bool)
        trunc = np.asarray(e.truncations, dtype=bool)
        if term[:-1].any() or trunc[:-1].any():
            raise DatasetFormatError(member, f"{where}: terminations/truncations set before the last step",
                                     "terminations")
        episodes.append(Episode(
            wire=obs[:, 1].astype(bool),
            actions=np.asarray(e.actions),  # integer-typed (checked from the file); the episode checks the range
            rewards=np.asarray(e.rewards).astype(np.float32),
            tip=np.asarray(e.infos["tip"], dtype=np.float32),
            torque=np.asarray(e.infos["torque"], dtype=np.float32),
            on_path=np.asarray(e.infos["on_path"]).astype(bool),
            terminated=bool(term[-1]),
            truncated=bool(trunc[-1]),
            meta=meta,
        ))
        name = m.get("casog_name")
        names.append(name.decode() if isinstance(name, bytes) else name)
    return Dataset(episodes, phantoms, [Path(f"{s}.npz") for s in unique_stems(names)])
