"""Hostile archives of issue 31 (points 3 and 4), built from the platform's own export.

Each builder takes the bytes of a ``GET /datasets/{id}/export.zip`` (LeRobot or Minari; ``annotations.json``
and all) or of nothing (the ``/sessions`` archives), changes one thing, and returns the archive to
post. They are used by ``tests/backend/test_hostile_inputs.py`` (each case's 4xx, memory and nothing
stored) and ``bench/bombs.py`` (the server's peak memory per case). Sizes are arguments: the tests and
the benchmark build the issue's own figures, a quick test may build smaller ones.

Nothing here holds a bomb unpacked: zeros are compressed piece by piece.
"""

from __future__ import annotations

import io
import json
import struct
import tempfile
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

MIB = 1 << 20
DATA_PARQUET = "data/chunk-000/file-000.parquet"
EPISODES_PARQUET = "meta/episodes/chunk-000/file-000.parquet"
INFO_JSON = "meta/info.json"


# ------------------------------------------------------------------------------------------ zips
def members(archive: bytes) -> dict[str, bytes]:
    with zipfile.ZipFile(io.BytesIO(archive)) as zf:
        return {i.filename: zf.read(i) for i in zf.infolist() if not i.is_dir()}


def rezip(files: dict[str, bytes], stored: frozenset[str] = frozenset()) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, data in files.items():
            zf.writestr(name, data, compress_type=zipfile.ZIP_STORED if name in stored else zipfile.ZIP_DEFLATED)
    return buf.getvalue()


def find(files: dict[str, bytes], suffix: str) -> str:
    """The one member whose name ends in ``suffix`` (the Minari export nests its dataset folder)."""
    found = [n for n in files if n.endswith(suffix)]
    assert len(found) == 1, (suffix, sorted(files))
    return found[0]


# --------------------------------------------------------------------------------- /sessions cases
def session_zip_bomb(n: int = 8, member_bytes: int = 60 * MIB) -> bytes:
    """Issue 31 point 3: a small zip of ``n`` ``.npz`` members of ``member_bytes`` zeros each (each under
    the episode limit, all under the upload limit)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=9) as zf:
        for i in range(n):
            info = zipfile.ZipInfo(f"ep{i}.npz")
            info.compress_type = zipfile.ZIP_DEFLATED
            piece = bytes(16 * MIB)
            with zf.open(info, "w") as m:
                for start in range(0, member_bytes, len(piece)):
                    m.write(piece[:min(len(piece), member_bytes - start)])
    return buf.getvalue()


# ------------------------------------------------------------------------------- malformed zips
def name_clash(files: dict[str, bytes]) -> bytes:
    """A member that is a file, and another that needs it to be a folder (``x`` and ``x/clash``)."""
    first = next(iter(files))
    return rezip({**files, f"{first}/clash": b"x"})


def long_name(files: dict[str, bytes], length: int = 300) -> bytes:
    """A member whose name is ``length`` characters (the file system's limit is 255 bytes a name)."""
    return rezip({**files, "a" * (length - 5) + ".json": b"{}"})


def bad_crc(files: dict[str, bytes], victim: str | None = None) -> bytes:
    """One member (stored, not deflated) with a byte of its data flipped: its CRC-32 no longer matches."""
    victim = victim or next(n for n, d in files.items() if len(d) > 16)
    archive = bytearray(rezip(files, stored=frozenset({victim})))
    with zipfile.ZipFile(io.BytesIO(bytes(archive))) as zf:
        info = zf.getinfo(victim)
    name_len, extra_len = struct.unpack("<HH", archive[info.header_offset + 26: info.header_offset + 30])
    data_at = info.header_offset + 30 + name_len + extra_len
    archive[data_at + len(files[victim]) // 2] ^= 0xFF
    return bytes(archive)


def replaced(export: bytes, suffix: str, data: bytes) -> bytes:
    """The export with the member ending in ``suffix`` replaced by ``data`` (a file that is not what its name says)."""
    files = members(export)
    files[find(files, suffix)] = data
    return rezip(files)


def truncated(archive: bytes) -> bytes:
    """The archive cut off before its end (the central directory is lost)."""
    return archive[: len(archive) * 2 // 3]


# -------------------------------------------------------------------------------- LeRobot cases
def _parquet(data: bytes):
    import pyarrow.parquet as pq

    return pq.read_table(io.BytesIO(data))


def _write_parquet(table, compression: str = "snappy") -> bytes:
    import pyarrow.parquet as pq

    buf = io.BytesIO()
    pq.write_table(table, buf, compression=compression)
    return buf.getvalue()


def parquet_bomb(export: bytes, pieces: int = 4, piece_bytes: int = 256 * MIB) -> bytes:
    """Issue 31 point 4: the data parquet gains a zstd column whose first ``pieces`` rows are
    ``piece_bytes`` zeros each (one row group per row, so that building it holds one piece at a time)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    files = members(export)
    table = _parquet(files[DATA_PARQUET])
    assert table.num_rows >= pieces, "the export needs at least `pieces` steps"
    zero = bytes(piece_bytes)
    schema = table.schema.append(pa.field("casog/junk", pa.large_binary()))
    with tempfile.TemporaryFile() as f:
        with pq.ParquetWriter(f, schema, compression="zstd") as w:
            for i in range(table.num_rows):
                junk = pa.array([zero if i < pieces else b""], pa.large_binary())
                w.write_table(table.slice(i, 1).append_column(schema.field("casog/junk"), junk))
        f.seek(0)
        files[DATA_PARQUET] = f.read()
    return rezip(files)


def many_episodes(export: bytes, n: int = 100_000) -> bytes:
    """Issue 31 point 4: ``n`` one-step episodes (the export's first step, repeated), ``info.json`` saying so."""
    import pyarrow as pa

    files = members(export)
    data, eps = _parquet(files[DATA_PARQUET]), _parquet(files[EPISODES_PARQUET])
    rng = pa.array(range(n), pa.int64())
    zero = pa.array([0] * n, pa.int64())
    data = data.take(zero)
    for col, values in (("episode_index", rng), ("index", rng), ("frame_index", zero)):
        data = data.set_column(data.schema.get_field_index(col), col, values)
    eps = eps.take(zero)
    for col, values in (("episode_index", rng), ("dataset_from_index", rng),
                        ("dataset_to_index", pa.array(range(1, n + 1), pa.int64())),
                        ("length", pa.array([1] * n, pa.int64()))):
        eps = eps.set_column(eps.schema.get_field_index(col), col, values)
    eps = eps.drop_columns(["casog/name"])
    info = json.loads(files[INFO_JSON])
    info.update(total_episodes=n, total_frames=n, splits={"train": f"0:{n}"})
    files.update({DATA_PARQUET: _write_parquet(data, "zstd"), EPISODES_PARQUET: _write_parquet(eps, "zstd"),
                  INFO_JSON: json.dumps(info).encode()})
    return rezip(files)


def png_of_zeros(width: int, height: int, channels: int = 1) -> bytes:
    """A valid 8-bit PNG (gray, or RGB with ``channels=3``) of zeros, compressed row by row."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    z = zlib.compressobj(9)
    row = bytes(1 + channels * width)
    idat = b"".join(z.compress(row) for _ in range(height)) + z.flush()
    color = 0 if channels == 1 else 2
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, color, 0, 0, 0))
            + chunk(b"IDAT", idat) + chunk(b"IEND", b""))


def png_bomb(export: bytes, side: int = 20_000) -> bytes:
    """Issue 31 point 4: the first wire frame is a ``side``² PNG and ``info.json`` declares that size."""
    import pyarrow as pa

    files = members(export)
    data = _parquet(files[DATA_PARQUET])
    col = data.column("observation.images.wire").combine_chunks()
    frames = col.field("bytes").to_pylist()
    frames[0] = png_of_zeros(side, side)
    wire = pa.StructArray.from_arrays([pa.array(frames, pa.binary()), col.field("path")], fields=list(col.type))
    data = data.set_column(data.schema.get_field_index("observation.images.wire"), "observation.images.wire", wire)
    info = json.loads(files[INFO_JSON])
    for key in ("observation.images.wire", "observation.images.vessel"):
        info["features"][key]["shape"] = [side, side, 1]
    files.update({DATA_PARQUET: _write_parquet(data), INFO_JSON: json.dumps(info).encode()})
    return rezip(files)


def lerobot_actions(export: bytes, kind: str) -> bytes:
    """The ``action`` column as ``kind``: ``"float"`` (1.5 on every row) or ``"string"`` (``"1"``)."""
    import pyarrow as pa

    files = members(export)
    data = _parquet(files[DATA_PARQUET])
    n = data.num_rows
    values = pa.array([1.5] * n, pa.float64()) if kind == "float" else pa.array(["1"] * n, pa.string())
    data = data.set_column(data.schema.get_field_index("action"), "action", values)
    files[DATA_PARQUET] = _write_parquet(data)
    return rezip(files)


# --------------------------------------------------------------------------------- Minari cases
def _edit_hdf5(export: bytes, edit: Callable) -> bytes:
    import h5py

    files = members(export)
    name = find(files, "data/main_data.hdf5")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "main_data.hdf5"
        path.write_bytes(files[name])
        with h5py.File(path, "r+") as f:
            edit(f)
        files[name] = path.read_bytes()
    return rezip(files)


def hdf5_bomb(export: bytes, shape: tuple[int, ...] = (11, 2, 6000, 6000)) -> bytes:
    """Issue 31 point 4: the first episode's observations declared ``shape`` uint8, gzip, never written
    (HDF5 gives the fill value for unwritten chunks: the file stays a few KB)."""
    def edit(f) -> None:
        del f["episode_0/observations"]
        f.create_dataset("episode_0/observations", shape=shape, dtype="uint8", compression="gzip",
                         chunks=(1, 1, *shape[2:]))
    return _edit_hdf5(export, edit)


def minari_actions(export: bytes, kind: str) -> bytes:
    """The first episode's actions as ``kind``: ``"float"`` (1.5) or ``"string"`` (``b"1"``)."""
    import numpy as np

    def edit(f) -> None:
        n = f["episode_0/actions"].shape[0]
        del f["episode_0/actions"]
        f["episode_0/actions"] = np.full(n, 1.5) if kind == "float" else np.array([b"1"] * n)
    return _edit_hdf5(export, edit)


# ------------------------------------------------------------------------------------ the corpus
@dataclass(frozen=True)
class Case:
    """One hostile input: where it goes, how to build it from the exports, the answer it must get."""

    name: str
    endpoint: str
    """``"sessions"`` (``POST /sessions``, an archive) or ``"lerobot"`` / ``"minari"`` (``POST /imports``)."""
    build: Callable[[dict[str, bytes]], bytes]
    """exports by format (``{"lerobot": zip, "minari": zip}``) → the archive to post"""
    status: int
    field: str | None = None
    """the ``error.field`` the answer must name (``None``: not checked)"""
    file: str | None = None
    """a substring of ``error.file`` (the member named)"""


def _session_npz_files(_: dict) -> dict[str, bytes]:
    from tests.backend.fakes import make_episode, npz_bytes

    return {"ep0.npz": npz_bytes(make_episode([0, 1, 2], seed=31)), "ep1.npz": npz_bytes(make_episode([0, 2], seed=32))}


def corpus(full: bool = True) -> list[Case]:
    """Every case of issue 31's points 3 and 4; ``full``: the issue's sizes (else ones that a small test
    limit refuses as surely, built in a fraction of the time)."""
    s = 1 if full else 16
    return [
        Case("session-zip-bomb", "sessions", lambda _: session_zip_bomb(8, 60 * MIB // s), 422, "<file>", "ep0.npz"),
        Case("session-bad-crc", "sessions", lambda e: bad_crc(_session_npz_files(e), "ep1.npz"), 422, "archive",
             "ep1.npz"),
        Case("session-long-name", "sessions", lambda e: long_name(_session_npz_files(e)), 422, "archive", "aaaa"),
        Case("session-truncated", "sessions", lambda e: truncated(rezip(_session_npz_files(e))), 422, "archive"),
        Case("parquet-bomb", "lerobot", lambda e: parquet_bomb(e["lerobot"], 4, 256 * MIB // s), 413, None,
             DATA_PARQUET),
        Case("many-episodes", "lerobot", lambda e: many_episodes(e["lerobot"], 100_000 if full else 5_000), 413,
             "total_episodes", INFO_JSON),
        Case("png-bomb", "lerobot", lambda e: png_bomb(e["lerobot"], 20_000 if full else 4_000), 413, None,
             INFO_JSON),
        Case("hdf5-bomb", "minari", lambda e: hdf5_bomb(e["minari"], (11, 2, 6000, 6000) if full else (11, 2, 1500, 1500)),
             413, "observations", "main_data.hdf5"),
        Case("name-clash", "lerobot", lambda e: name_clash(members(e["lerobot"])), 422, "archive", "/clash"),
        Case("long-name", "minari", lambda e: long_name(members(e["minari"])), 422, "archive", "aaaa"),
        Case("bad-crc", "lerobot", lambda e: bad_crc(members(e["lerobot"]), INFO_JSON), 422, "archive", INFO_JSON),
        Case("truncated", "minari", lambda e: truncated(e["minari"]), 422, "archive"),
        Case("garbage-parquet", "lerobot", lambda e: replaced(e["lerobot"], DATA_PARQUET, b"PAR1 not parquet"), 422,
             None, DATA_PARQUET),
        Case("garbage-hdf5", "minari", lambda e: replaced(e["minari"], "data/main_data.hdf5", b"\x89HDF not hdf5"),
             422, None, "main_data.hdf5"),
        Case("float-actions", "lerobot", lambda e: lerobot_actions(e["lerobot"], "float"), 422, "action",
             DATA_PARQUET),
        Case("string-actions", "lerobot", lambda e: lerobot_actions(e["lerobot"], "string"), 422, "action",
             DATA_PARQUET),
        Case("minari-float-actions", "minari", lambda e: minari_actions(e["minari"], "float"), 422, "actions",
             "main_data.hdf5"),
        Case("minari-string-actions", "minari", lambda e: minari_actions(e["minari"], "string"), 422, "actions",
             "main_data.hdf5"),
    ]


def post(http, case: Case, archive: bytes):
    """Post ``archive`` where ``case`` goes (``http``: an httpx client or a TestClient)."""
    files = {"archive": ("hostile.zip", archive, "application/zip")}
    if case.endpoint == "sessions":
        return http.post("/api/v1/sessions", data={"metadata": json.dumps({"notes": case.name})}, files=files)
    return http.post("/api/v1/imports", data={"format": case.endpoint}, files=files)


def export(http, dataset_id: int, fmt: str) -> bytes:
    r = http.get(f"/api/v1/datasets/{dataset_id}/export.zip", params={"format": fmt})
    assert r.status_code == 200, r.text
    return r.content
