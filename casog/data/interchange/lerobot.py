"""LeRobotDataset v3.0, written and read with pyarrow alone.

The layout and the metadata follow LeRobot's own writer (``lerobot/datasets/lerobot_dataset.py`` and
``utils.py``, lerobot 0.4.4, ``CODEBASE_VERSION = "v3.0"``)::

    OUT/README.md                                  dataset card (the mapping below, in words)
    OUT/meta/info.json                             codebase_version, fps, features, paths, totals
    OUT/meta/stats.json                            min/max/mean/std/count/q01..q99 per feature
    OUT/meta/tasks.parquet                         task string (the pandas index) → task_index
    OUT/meta/episodes/chunk-000/file-000.parquet   one row per episode (+ stats/…, casog/…, final/…)
    OUT/data/chunk-000/file-000.parquet            one row per step
    OUT/meta/casog/phantoms/<id>.json|png          our phantoms (LeRobot ignores the folder)

Row t of an episode is (o_t, a_t, r_t): ``observation.images.wire`` / ``observation.images.vessel``
(PNG, 8-bit gray, lossless — never a video for binary masks), ``observation.state`` = (tip x, tip y,
torque, on_path), ``action`` = a_t (an index into ``casog.sim.actions.ACTIONS``), ``next.reward`` =
r_t, the reward of a_t, and ``next.done`` / ``next.truncated`` on the last row. LeRobot rows hold one
observation each, so the last one, o_T, lives in the episode's metadata row
(``final/observation.images.wire``, ``final/observation.state``).

``lerobot`` itself pins torch < 2.11, which our constraints forbid; tests load these files with the
real ``LeRobotDataset`` from a separate virtual environment (docs/interchange.md).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from casog.data.dataset import Dataset
from casog.data.episode import Episode
from casog.data.interchange import (
    MAPPING_HINT,
    MAX_PHANTOMS,
    DatasetFormatError,
    DatasetTooLarge,
    ReadLimits,
    checked_phantom,
    decoded_bytes,
    image_shape,
    mask_to_png,
    png_to_mask,
    read_json,
    relative,
    unique_stems,
)
from casog.sim.actions import ACTION_NAMES, N_ACTIONS

CODEBASE_VERSION = "v3.0"
FPS = 2  # one action every 0.5 s
CHUNKS_SIZE = 1000  # LeRobot's DEFAULT_CHUNK_SIZE: files per chunk folder
DATA_FILE_SIZE_IN_MB = 100  # LeRobot's DEFAULT_DATA_FILE_SIZE_IN_MB
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
PHANTOMS_DIR = "meta/casog/phantoms"
STATE_NAMES = ["tip_x", "tip_y", "torque", "on_path"]
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # LeRobot's DEFAULT_QUANTILES
TASK = "deliver the guidewire to the target of phantom {phantom_id}"
IMAGE_KEYS = ("observation.images.wire", "observation.images.vessel")

DEFAULT_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}


def features(shape: tuple[int, int]) -> dict[str, dict[str, Any]]:
    """info.json's ``features`` for images of ``shape`` (H, W)."""
    h, w = shape
    image = {"dtype": "image", "shape": [h, w, 1], "names": ["height", "width", "channels"]}
    return {
        "observation.images.wire": image,
        "observation.images.vessel": dict(image),
        "observation.state": {"dtype": "float32", "shape": [len(STATE_NAMES)], "names": list(STATE_NAMES)},
        "action": {"dtype": "int64", "shape": [1], "names": ["action_index"]},
        "next.reward": {"dtype": "float32", "shape": [1], "names": None},
        "next.done": {"dtype": "bool", "shape": [1], "names": None},
        "next.truncated": {"dtype": "bool", "shape": [1], "names": None},
        **DEFAULT_FEATURES,
    }


# ---------------------------------------------------------------------------------------- stats
def _vector_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot's per-feature stats of (N,) or (N, k) values: each stat has shape (k,) ((1,) for a scalar)."""
    x = np.asarray(x, dtype=np.float64).reshape(len(x), -1)
    out = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}
    for q, v in zip(QUANTILES, np.quantile(x, QUANTILES, axis=0), strict=True):
        out[f"q{round(q * 100):02d}"] = v
    return out


def _mask_stats(positives: int, total: int, frames: int) -> dict[str, np.ndarray]:
    """Stats of a one-channel 0/255 image feature, in LeRobot's image layout: (C, 1, 1), scaled to
    [0, 1]. Exact from the count of set pixels (a binary image's distribution is two numbers)."""
    p = positives / max(total, 1)
    v = lambda a: np.array(a, dtype=np.float64).reshape(1, 1, 1)  # noqa: E731
    out = {"min": v(0.0 if p < 1 else 1.0), "max": v(1.0 if p > 0 else 0.0), "mean": v(p),
           "std": v(np.sqrt(p * (1 - p))), "count": np.array([frames])}
    for q in QUANTILES:  # the empirical quantile of a Bernoulli(p) sample
        out[f"q{round(q * 100):02d}"] = v(1.0 if q > 1 - p else 0.0)
    return out


def _jsonable(stats: dict[str, dict[str, np.ndarray]]) -> dict:
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}


# ---------------------------------------------------------------------------------------- parquet
def _hf_feature(ft: dict) -> dict:
    """The ``datasets`` feature (serialised) that LeRobot builds from an info.json feature
    (``get_hf_features_from_features``), for the parquet schema's ``huggingface`` metadata."""
    if ft["dtype"] == "image":
        return {"_type": "Image"}
    if list(ft["shape"]) == [1]:
        return {"dtype": ft["dtype"], "_type": "Value"}
    return {"feature": {"dtype": ft["dtype"], "_type": "Value"}, "length": ft["shape"][0], "_type": "List"}


def _frame_table(pa: Any, rows: dict[str, list], feats: dict) -> Any:
    image_type = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    cols = {}
    for key, ft in feats.items():
        values = rows[key]
        if ft["dtype"] == "image":
            cols[key] = pa.array([{"bytes": b, "path": None} for b in values], type=image_type)
        elif list(ft["shape"]) == [1]:
            cols[key] = pa.array(np.asarray(values).reshape(-1), type=pa.from_numpy_dtype(np.dtype(ft["dtype"])))
        else:
            flat = pa.array(np.concatenate(values).astype(ft["dtype"]).reshape(-1))
            cols[key] = pa.FixedSizeListArray.from_arrays(flat, ft["shape"][0])
    meta = {"huggingface": json.dumps({"info": {"features": {k: _hf_feature(f) for k, f in feats.items()}}})}
    return pa.table(cols).replace_schema_metadata(meta)


def _tasks_table(pa: Any, tasks: list[str]) -> Any:
    """meta/tasks.parquet as pandas writes ``DataFrame({"task_index": ...}, index=tasks)`` (LeRobot reads
    it with ``pd.read_parquet`` and looks tasks up in the index), without needing pandas here."""
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
             "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object",
             "metadata": None},
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                      "__index_level_0__": pa.array(tasks, pa.string())})
    return table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)})


# ---------------------------------------------------------------------------------------- write
def _episode_rows(ep: Episode, vessel_png: bytes, ep_index: int, first: int, task_index: int) -> dict[str, list]:
    t = ep.length
    state = np.column_stack([ep.tip, ep.torque, ep.on_path.astype(np.float32)]).astype(np.float32)  # (T+1, 4)
    last = np.arange(t) == t - 1
    return {
        "observation.images.wire": [mask_to_png(ep.wire[i]) for i in range(t)],
        "observation.images.vessel": [vessel_png] * t,
        "observation.state": list(state[:t]),
        "action": list(ep.actions.astype(np.int64)),
        "next.reward": list(ep.rewards.astype(np.float32)),
        "next.done": list(last & bool(ep.terminated)),
        "next.truncated": list(last & bool(ep.truncated)),
        "timestamp": list((np.arange(t) / FPS).astype(np.float32)),
        "frame_index": list(range(t)),
        "episode_index": [ep_index] * t,
        "index": list(range(first, first + t)),
        "task_index": [task_index] * t,
    }


def _feature_stats(rows: dict[str, list], feats: dict, wire_on: int, vessel_on: int, pixels: int) -> dict:
    n = len(rows["index"])
    stats = {}
    for key in feats:
        if key == "observation.images.wire":
            stats[key] = _mask_stats(wire_on, n * pixels, n)
        elif key == "observation.images.vessel":
            stats[key] = _mask_stats(vessel_on, n * pixels, n)
        else:
            stats[key] = _vector_stats(np.stack([np.asarray(v) for v in rows[key]]))
    return stats


def write_lerobot(dataset: Dataset, out: str | os.PathLike, task: str = TASK, overwrite: bool = False) -> Path:
    """Write ``dataset`` as a LeRobotDataset v3.0 folder ``out`` (``repo_id`` is free: pass ``root=out``)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    out = Path(out)
    if out.exists() and any(out.iterdir()):
        # only ever delete what is recognisably a LeRobot dataset, never an arbitrary folder
        if not (overwrite and (out / "meta" / "info.json").is_file()):
            raise FileExistsError(f"{out}: not empty" + ("" if overwrite else
                                  " (overwrite=True replaces an earlier LeRobot export)"))
        shutil.rmtree(out)
    shapes = {ep.image_shape for ep in dataset.episodes}
    if len(shapes) != 1:
        raise ValueError(f"LeRobot needs one image size per dataset; episodes have {sorted(shapes)}")
    shape = shapes.pop()
    feats = features(shape)
    pixels = shape[0] * shape[1]
    phantom_ids = sorted({ep.meta["phantom_id"] for ep in dataset.episodes})
    tasks = [task.format(phantom_id=pid) for pid in phantom_ids]
    if len(set(tasks)) != len(tasks):
        tasks = [f"{task} ({pid})" for pid in phantom_ids]
    vessel = {pid: dataset.phantoms[pid].vessel_mask for pid in phantom_ids}
    vessel_png = {pid: mask_to_png(m) for pid, m in vessel.items()}
    stems = [p.stem for p in dataset.paths]

    all_rows: dict[str, list] = {k: [] for k in feats if k not in IMAGE_KEYS}  # for stats.json
    file_rows: dict[str, list] = {k: [] for k in feats}
    episode_rows: list[dict] = []
    chunk, file, file_bytes, first = 0, 0, 0, 0
    wire_on_total = vessel_on_total = 0

    def flush() -> None:
        if not file_rows["index"]:
            return
        path = out / DATA_PATH.format(chunk_index=chunk, file_index=file)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(_frame_table(pa, file_rows, feats), path, compression="snappy")
        for v in file_rows.values():
            v.clear()

    for e, ep in enumerate(dataset.episodes):
        pid = ep.meta["phantom_id"]
        rows = _episode_rows(ep, vessel_png[pid], e, first, phantom_ids.index(pid))
        size = sum(len(b) for b in rows["observation.images.wire"]) + 64 * ep.length
        if file_rows["index"] and file_bytes + size > DATA_FILE_SIZE_IN_MB * 2**20:
            flush()
            chunk, file = (chunk + 1, 0) if file == CHUNKS_SIZE - 1 else (chunk, file + 1)
            file_bytes = 0
        file_bytes += size
        wire_on = int(ep.wire[: ep.length].sum())
        vessel_on = int(vessel[pid].sum()) * ep.length
        wire_on_total += wire_on
        vessel_on_total += vessel_on
        final_state = np.array([*ep.tip[-1], ep.torque[-1], float(ep.on_path[-1])], dtype=np.float32)
        row = {
            "episode_index": e,
            "tasks": [tasks[phantom_ids.index(pid)]],
            "length": ep.length,
            "data/chunk_index": chunk,
            "data/file_index": file,
            "dataset_from_index": first,
            "dataset_to_index": first + ep.length,
            "meta/episodes/chunk_index": 0,
            "meta/episodes/file_index": 0,
            "casog/name": stems[e],
            "casog/meta": json.dumps(ep.meta, sort_keys=True),
            "final/observation.images.wire": mask_to_png(ep.wire[-1]),
            "final/observation.state": final_state.tolist(),
        }
        for key, st in _feature_stats(rows, feats, wire_on, vessel_on, pixels).items():
            for name, value in st.items():
                row[f"stats/{key}/{name}"] = np.asarray(value).tolist()
        episode_rows.append(row)
        for k in feats:
            file_rows[k].extend(rows[k])
            if k not in IMAGE_KEYS:
                all_rows[k].extend(rows[k])
        first += ep.length
    flush()

    n_frames = first
    stats = _feature_stats(all_rows, feats, wire_on_total, vessel_on_total, pixels)
    meta = out / "meta"
    meta.mkdir(parents=True, exist_ok=True)
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": "casog_guidewire_delivery",
        "total_episodes": len(dataset.episodes),
        "total_frames": n_frames,
        "total_tasks": len(tasks),
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILE_SIZE_IN_MB,
        "video_files_size_in_mb": 200,
        "fps": FPS,
        "splits": {"train": f"0:{len(dataset.episodes)}"},
        "data_path": DATA_PATH,
        "video_path": None,
        "features": feats,
    }
    (meta / "info.json").write_text(json.dumps(info, indent=4))
    (meta / "stats.json").write_text(json.dumps(_jsonable(stats), indent=4))
    pq.write_table(_tasks_table(pa, tasks), meta / "tasks.parquet")
    ep_path = out / EPISODES_PATH.format(chunk_index=0, file_index=0)
    ep_path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(episode_rows), ep_path, compression="snappy")
    for ph in dataset.phantoms.values():
        ph.save(out / PHANTOMS_DIR)
    (out / "README.md").write_text(_card(info, tasks))
    return out


def _card(info: dict, tasks: list[str]) -> str:
    actions = "\n".join(f"| {i} | {ACTION_NAMES[i]} |" for i in range(N_ACTIONS))
    return f"""---
license: mit
task_categories:
- robotics
tags:
- LeRobot
- casog
- offline-rl
configs:
- config_name: default
  data_files: data/*/*.parquet
---

# Guidewire-delivery demonstrations (casog)

Written by `casog export --format lerobot` from a casog dataset folder: {info['total_episodes']} episodes,
{info['total_frames']} steps, {info['fps']} steps per second (one action every 0.5 s), simulator
`casog/GuidewireDelivery-v0` (gymnasium).

## What a row is

Row `t` of an episode holds the observation `o_t`, the action `a_t` taken from it and the reward of
that action: **`next.reward` at row `t` is `r_t`, the reward of `action` at row `t`** (the same
convention as Minari and gymnasium: `step(a_t)` returns `r_t`).

| feature | meaning |
|---|---|
| `observation.images.wire` | guidewire mask of `o_t`: 8-bit grayscale PNG, 0 or 255 (lossless; no video) |
| `observation.images.vessel` | vessel mask of the phantom (the same image on every row of an episode) |
| `observation.state` | tip x, tip y (pixels), motor-torque proxy, tip on the correct path (0/1) |
| `action` | `a_t`, an index into the table below |
| `next.reward` | `r_t`, the reward of `a_t` |
| `next.done` | true on the last row when the episode terminated (success, torque limit, left the model) |
| `next.truncated` | true on the last row when the episode was cut off (time limit, operator stop) |

The last observation `o_T` (after the last action) has no row; it is kept in the episode's row of
`meta/episodes/`: `final/observation.images.wire` (PNG bytes) and `final/observation.state`.
`casog/meta` there is the episode's own metadata (JSON: operator, phantom, outcome, seed, ...),
`casog/name` its file name. The phantoms' graphs and vessel masks are in `meta/casog/phantoms/`.
`casog import --format lerobot` turns this folder back into casog episodes, unchanged.

## Actions

| index | action |
|---|---|
{actions}

## Tasks

{chr(10).join(f"- {t}" for t in tasks)}
"""


# ---------------------------------------------------------------------------------------- read
FRAME_COLUMNS = ("observation.images.wire", "observation.state", "action", "next.reward", "next.done",
                 "next.truncated", "frame_index", "episode_index")
EPISODE_COLUMNS = ("episode_index", "length", "casog/name", "casog/meta", "final/observation.images.wire",
                   "final/observation.state")


def _parquet_files(pq: Any, src: Path, folder: str) -> list[tuple[str, Any]]:
    """(name relative to ``src``, ``pq.ParquetFile``) of ``folder/chunk-*/file-*.parquet``: footers only."""
    paths = sorted((src / folder).glob("chunk-*/file-*.parquet"))
    if not paths:
        raise DatasetFormatError(folder, "no parquet files (chunk-*/file-*.parquet)")
    out = []
    for p in paths:
        member = relative(p, src)
        try:
            out.append((member, pq.ParquetFile(p)))
        except (OSError, ValueError) as e:
            raise DatasetFormatError(member, f"not a readable parquet file ({type(e).__name__})") from None
    return out


def _declared_bytes(f: Any) -> int:
    """The uncompressed bytes a parquet file declares (each row group's total, or its columns' sum if
    that is more): what reading it whole would allocate."""
    md, total = f.metadata, 0
    for i in range(md.num_row_groups):
        rg = md.row_group(i)
        columns = sum(max(0, rg.column(j).total_uncompressed_size) for j in range(rg.num_columns))
        total += max(rg.total_byte_size, columns, 0)
    return total


def _check_types(pa: Any, member: str, schema: Any, columns: tuple[str, ...]) -> None:
    """Each column we read has the type we write (strict: a float or string action is refused, never cast)."""
    t = pa.types
    rules = {
        "action": (t.is_integer, "integers (indices into the action table)"),
        "frame_index": (t.is_integer, "integers"),
        "episode_index": (t.is_integer, "integers"),
        "length": (t.is_integer, "integers"),
        "next.reward": (lambda x: t.is_floating(x) or t.is_integer(x), "numbers"),
        "next.done": (t.is_boolean, "booleans"),
        "next.truncated": (t.is_boolean, "booleans"),
        "observation.state": (lambda x: (t.is_list(x) or t.is_fixed_size_list(x)) and t.is_floating(x.value_type),
                              "lists of floats"),
        "final/observation.state": (lambda x: (t.is_list(x) or t.is_fixed_size_list(x))
                                    and (t.is_floating(x.value_type) or t.is_integer(x.value_type)),
                                    "lists of numbers"),
        "casog/name": (lambda x: t.is_string(x) or t.is_large_string(x) or t.is_null(x), "strings"),
        "casog/meta": (lambda x: t.is_string(x) or t.is_large_string(x) or t.is_null(x), "strings"),
        "final/observation.images.wire": (lambda x: t.is_binary(x) or t.is_large_binary(x), "PNG bytes"),
        "observation.images.wire": (lambda x: t.is_struct(x) and x.get_field_index("bytes") >= 0
                                    and (t.is_binary(x.field("bytes").type) or t.is_large_binary(x.field("bytes").type)),
                                    "images ({bytes, path})"),
    }
    names = set(schema.names)
    for col in columns:
        if col not in names:
            if col == "casog/name" or col == "casog/meta":
                continue
            raise DatasetFormatError(member, f"column {col!r} missing (not a casog export)", col)
        ok, what = rules[col]
        typ = schema.field(col).type
        if not ok(typ):
            raise DatasetFormatError(member, f"column {col!r} is {typ}; it must hold {what}", col)


INFO = "meta/info.json"


def read_info(src: Path, limits: ReadLimits) -> tuple[dict, int, dict]:
    """A LeRobot v3 folder's ``meta/info.json``: the whole of it, its episode count (checked against
    ``limits`` first, before any episode is looked at) and its features (``{}`` when absent)."""
    if not (src / INFO).exists():
        raise DatasetFormatError(INFO, "missing: not a LeRobot dataset")
    info = read_json(src / INFO, src)
    if not str(info.get("codebase_version", "")).startswith("v3."):
        raise DatasetFormatError(INFO, f"codebase_version {str(info.get('codebase_version'))[:40]!r}; only v3.x "
                                 "is read", "codebase_version")
    total = info.get("total_episodes")
    if not isinstance(total, int) or isinstance(total, bool) or total < 0:
        raise DatasetFormatError(INFO, f"total_episodes is {str(total)[:40]!r}, not a count", "total_episodes")
    limits.episodes(INFO, total, "total_episodes")
    feats = info.get("features")
    return info, total, feats if isinstance(feats, dict) else {}


def read_lerobot(src: str | os.PathLike, limits: ReadLimits | None = None) -> Dataset:
    """Read a LeRobotDataset v3.0 folder written by :func:`write_lerobot` back into episodes.

    It needs our features (wire masks, state, action, reward) and the phantoms in
    ``meta/casog/phantoms``; anything else is refused with a message naming what is missing. With
    ``limits``, the episode count (``info.json``, then the episode files' row counts) and the declared
    sizes (image sides, row groups uncompressed, masks decoded) are checked before any row is read."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    limits = limits or ReadLimits()
    src = Path(src)
    info_name = INFO
    info, total, feats = read_info(src, limits)
    missing = [k for k in ("observation.images.wire", "observation.state", "action", "next.reward",
                           "next.done", "next.truncated") if k not in feats]
    if missing:
        raise DatasetFormatError(info_name, f"features {missing} missing: not a casog export; {MAPPING_HINT}",
                                 "mapping")
    wire_ft = feats["observation.images.wire"]
    h, w = image_shape(info_name, wire_ft.get("shape") if isinstance(wire_ft, dict) else None,
                       "features.observation.images.wire.shape")

    episode_files = _parquet_files(pq, src, "meta/episodes")
    n_episodes = sum(f.metadata.num_rows for _, f in episode_files)
    limits.episodes(episode_files[0][0], n_episodes, "episodes")
    if n_episodes != total:
        raise DatasetFormatError(episode_files[0][0], f"{n_episodes} episode rows, info.json says {total}", "episodes")
    data_files = _parquet_files(pq, src, "data")
    n_frames = sum(f.metadata.num_rows for _, f in data_files)
    declared = 0
    for member, f in episode_files + data_files:
        declared += _declared_bytes(f)
        limits.bytes(member, declared, "the parquet files unpack to more (row groups' uncompressed sizes)")
    masks = decoded_bytes((n_frames + n_episodes, h, w))
    limits.bytes(data_files[0][0], declared + masks, f"{n_frames + n_episodes} masks of {h}x{w} decoded, with "
                 "the parquet files")
    for member, f in episode_files:
        _check_types(pa, member, f.schema_arrow, EPISODE_COLUMNS)
    for member, f in data_files:
        _check_types(pa, member, f.schema_arrow, FRAME_COLUMNS)

    phantom_jsons = sorted((src / PHANTOMS_DIR).glob("*.json"))
    if len(phantom_jsons) > MAX_PHANTOMS:
        raise DatasetTooLarge(PHANTOMS_DIR, f"{len(phantom_jsons)} phantoms, more than {MAX_PHANTOMS}")
    phantoms = {}
    for p in phantom_jsons:
        ph = checked_phantom(p, src)
        phantoms[ph.id] = ph
    if not phantoms:
        raise DatasetFormatError(PHANTOMS_DIR, "no phantoms (not a casog export)")

    def read(files: list[tuple[str, Any]], columns: tuple[str, ...]) -> Any:
        return pa.concat_tables([f.read(columns=[c for c in columns if c in f.schema_arrow.names])
                                 for _, f in files], promote_options="default")

    episodes_table = read(episode_files, EPISODE_COLUMNS).to_pylist()
    data = read(data_files, FRAME_COLUMNS)
    data_member = data_files[0][0] if len(data_files) == 1 else "data"
    ep_member = episode_files[0][0] if len(episode_files) == 1 else "meta/episodes"
    ep_index = data.column("episode_index").to_numpy()
    frame_index = data.column("frame_index").to_numpy()
    order = np.lexsort((frame_index, ep_index))
    ep_sorted = ep_index[order]
    episodes, names = [], []
    for row in sorted(episodes_table, key=lambda r: r["episode_index"]):
        e, t = int(row["episode_index"]), int(row["length"])
        where = f"episode {e}"
        lo, hi = np.searchsorted(ep_sorted, [e, e + 1])
        idx = order[lo:hi]
        if len(idx) != t or not np.array_equal(frame_index[idx], np.arange(t)):
            raise DatasetFormatError(data_member, f"{where}: {len(idx)} rows with frame_index 0..{t - 1} expected",
                                     "frame_index")
        rows = data.take(pa.array(idx))
        wire_png = [d["bytes"] for d in rows.column("observation.images.wire").to_pylist()]
        wire = [png_to_mask(b, (h, w), f"{where}: wire mask {i}", data_member, "observation.images.wire")
                for i, b in enumerate(wire_png)]
        wire.append(png_to_mask(row["final/observation.images.wire"], (h, w), f"{where}: final wire mask",
                                ep_member, "final/observation.images.wire"))
        try:
            state = np.concatenate([np.asarray(rows.column("observation.state").to_pylist(), dtype=np.float32)
                                    .reshape(t, len(STATE_NAMES)),
                                    np.asarray(row["final/observation.state"], dtype=np.float32).reshape(1, -1)])
        except (ValueError, TypeError):
            raise DatasetFormatError(data_member, f"{where}: observation.state is not {len(STATE_NAMES)} numbers a "
                                     "row", "observation.state") from None
        done = rows.column("next.done").to_numpy(zero_copy_only=False).astype(bool)
        trunc = rows.column("next.truncated").to_numpy(zero_copy_only=False).astype(bool)
        if done[:-1].any() or trunc[:-1].any():
            raise DatasetFormatError(data_member, f"{where}: next.done/next.truncated set before the last row",
                                     "next.done")
        try:
            meta = json.loads(row["casog/meta"]) if row.get("casog/meta") else {}
        except ValueError:
            raise DatasetFormatError(ep_member, f"{where}: casog/meta is not JSON", "casog/meta") from None
        episodes.append(Episode(
            wire=np.stack(wire),
            actions=rows.column("action").to_numpy(),  # integer-typed (checked above); the episode checks the range
            rewards=rows.column("next.reward").to_numpy().astype(np.float32),
            tip=state[:, :2].copy(),
            torque=state[:, 2].copy(),
            on_path=state[:, 3] > 0.5,
            terminated=bool(done[-1]),
            truncated=bool(trunc[-1]),
            meta=meta,
        ))
        names.append(row.get("casog/name"))
    return Dataset(episodes, phantoms, [Path(f"{s}.npz") for s in unique_stems(names)])
