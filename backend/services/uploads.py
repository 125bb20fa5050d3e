"""Uploading a demonstration session: validate every file with the library, then store all or nothing.

Validation is the library's (:func:`casog.data.episode.episode_from_npz`), never a copy of it. The
session is idempotent by content hash: the same metadata with the same files returns the stored ids.
"""

from __future__ import annotations

import datetime as dt
import io
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np
from sqlalchemy import insert, select
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from backend import models
from backend.blobs import BlobStore, blob_batch, dump_json, sha256_hex
from backend.errors import Conflict, InvalidInput, NotFound, TooLarge
from backend.schemas import OperatorCreate, SessionCreate
from casog.data.episode import Episode, EpisodeFormatError, episode_from_npz
from casog.data.stats import episode_stats


@dataclass
class UploadedFile:
    name: str
    data: bytes


@dataclass(frozen=True)
class Limits:
    max_episode_bytes: int
    max_files: int
    max_total_bytes: int


@dataclass
class _Checked:
    file: UploadedFile
    sha: str
    episode: Episode


def files_from_archive(archive: UploadedFile, limits: Limits) -> list[UploadedFile]:
    """The ``*.npz`` members of a zip archive (e.g. a zipped dataset folder), sizes checked before reading."""
    try:
        zf = zipfile.ZipFile(io.BytesIO(archive.data))
    except zipfile.BadZipFile as e:
        raise InvalidInput(f"not a zip archive ({e})", file=archive.name, field="<file>") from None
    with zf:
        infos = [i for i in zf.infolist() if not i.is_dir() and i.filename.endswith(".npz")
                 and not PurePosixPath(i.filename).name.startswith(".")]
        if len(infos) > limits.max_files:
            raise TooLarge(f"{len(infos)} episode files, more than the limit of {limits.max_files}",
                           file=archive.name)
        total = 0
        out = []
        for info in infos:
            if info.file_size > limits.max_episode_bytes:
                raise TooLarge(f"{info.file_size} bytes unpacked, more than {limits.max_episode_bytes}",
                               file=info.filename)
            total += info.file_size
            if total > limits.max_total_bytes:
                raise TooLarge(f"archive unpacks to more than {limits.max_total_bytes} bytes", file=archive.name)
            out.append(UploadedFile(info.filename, zf.read(info)))
    return out


ZIP_MAGIC = b"PK\x03\x04"
NPY_HEADER_MAX = 10_000  # numpy's own bound on an .npy header


def _member_field(member: str) -> str:
    return member.removesuffix(".npy")


def check_npz_members(f: UploadedFile, max_unpacked: int) -> None:
    """Refuse an ``.npz`` whose arrays would not fit the limits, from the zip and ``.npy`` headers alone.

    ``np.load`` allocates each array from the shape its ``.npy`` header declares and only then reads
    the data, so a 3 MiB file can make it allocate gigabytes (or a declared 8 TiB raise a
    ``MemoryError``). Here, before any array is read: the members' unpacked sizes (zip headers; the
    zip reader never returns more than a member declares) sum to at most ``max_unpacked``, and each
    member is an ``.npy`` of a plain dtype whose declared shape accounts for exactly its unpacked
    bytes. After this, loading a member allocates at most its unpacked size.
    """
    if not f.data.startswith(ZIP_MAGIC):
        head = f.data[:16]
        raise InvalidInput(f"not an .npz archive: an episode file is a zip of .npy arrays (np.savez), "
                           f"this one starts with {head!r}" if head else "the file is empty",
                           file=f.name, field="<file>")
    try:
        zf = zipfile.ZipFile(io.BytesIO(f.data))
    except (zipfile.BadZipFile, ValueError, EOFError) as e:
        raise InvalidInput(f"not a readable .npz archive ({e})", file=f.name, field="<file>") from None
    with zf:
        total = 0
        for info in zf.infolist():
            member = info.filename
            total += info.file_size
            if total > max_unpacked:
                raise TooLarge(f"member {member!r} unpacks to {info.file_size} bytes: the episode's arrays "
                               f"would take more than the limit of {max_unpacked} bytes",
                               file=f.name, field=_member_field(member))
            try:
                with zf.open(info) as m:
                    version = np.lib.format.read_magic(m)
                    if version == (1, 0):
                        shape, _, dtype = np.lib.format.read_array_header_1_0(m, max_header_size=NPY_HEADER_MAX)
                    elif version == (2, 0):
                        shape, _, dtype = np.lib.format.read_array_header_2_0(m, max_header_size=NPY_HEADER_MAX)
                    else:
                        raise ValueError(f".npy format version {version} not accepted")
                    header_bytes = m.tell()
            except (ValueError, OSError, EOFError, RuntimeError, NotImplementedError,
                    zipfile.BadZipFile, SyntaxError) as e:
                raise InvalidInput(f"member {member!r} is not a readable .npy array ({e})",
                                   file=f.name, field=_member_field(member)) from None
            if dtype.hasobject:
                raise InvalidInput(f"member {member!r} holds Python objects (dtype {dtype}); episode arrays "
                                   "are plain numbers", file=f.name, field=_member_field(member))
            declared = math.prod(shape) * dtype.itemsize  # Python ints: no overflow
            if declared > max_unpacked:
                raise TooLarge(f"member {member!r} declares shape {shape} of {dtype}, {declared} bytes: more "
                               f"than the limit of {max_unpacked}", file=f.name, field=_member_field(member))
            if header_bytes + declared != info.file_size:
                raise InvalidInput(f"member {member!r} declares shape {shape} of {dtype} ({declared} bytes) "
                                   f"but holds {info.file_size - header_bytes}",
                                   file=f.name, field=_member_field(member))


def parse_episode(f: UploadedFile, max_unpacked: int) -> Episode:
    """Validate one uploaded ``.npz`` with the library's loader; errors name the file and field.

    Sizes are checked from the headers first (:func:`check_npz_members`), so what loading allocates is
    bounded by ``max_unpacked`` plus the masks unpacked (8 bytes per packed byte)."""
    check_npz_members(f, max_unpacked)
    try:
        with np.load(io.BytesIO(f.data), allow_pickle=False) as z:
            return episode_from_npz(z, f.name)
    except EpisodeFormatError as e:
        raise InvalidInput(e.problem, file=f.name, field=e.field) from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        raise InvalidInput(f"not a readable .npz archive ({e})", file=f.name, field="<file>") from None
    except MemoryError:
        raise TooLarge("the server has not the memory to unpack this episode now", file=f.name) from None


def stat_columns(ep: Episode) -> dict[str, int]:
    """The episode row's columns of the paper's tables, counted by the library
    (:func:`casog.data.stats.episode_stats`). The stored and served names keep the paper's table's words
    ("high-speed rotation"); this is the one place that maps the library's ``fast``/``slow`` onto them."""
    s = episode_stats(ep)
    return {"backward_steps": s.backward_steps, "high_speed_rotations": s.fast_rotations,
            "low_speed_rotations": s.slow_rotations}


def _resolve(meta_value: str | None, checked: list[_Checked], key: str) -> str:
    """The session's operator/phantom: the metadata's, which every episode must match, or the episodes'."""
    for c in checked:
        v = str(c.episode.meta[key])
        if meta_value is None:
            meta_value = v
        elif v != meta_value:
            raise InvalidInput(f"episode names {v!r} but the session is {meta_value!r}",
                               file=c.file.name, field=f"meta.{key}")
    assert meta_value is not None
    return meta_value


def _get_or_create_operator(db: Session, op: OperatorCreate) -> models.Operator:
    """The operator's row, inserted in this transaction if new. ``ON CONFLICT DO NOTHING``: two first
    uploads of one operator at once must both succeed, not fail on the unique ``anon_id``."""
    query = select(models.Operator).where(models.Operator.anon_id == op.anon_id)
    row = db.scalar(query)
    if row is None:
        dialect_insert = pg_insert if db.get_bind().dialect.name == "postgresql" else sqlite_insert
        db.execute(dialect_insert(models.Operator)
                   .values(anon_id=op.anon_id, display_name=op.display_name, experience=op.experience)
                   .on_conflict_do_nothing(index_elements=["anon_id"]))
        row = db.scalar(query)
    assert row is not None
    return row


def _clash(db: Session, checked: list[_Checked]) -> Conflict | None:
    """A conflict if one of these episode files is stored already (in another session)."""
    clash = db.scalars(select(models.Episode).where(models.Episode.blob_key.in_([c.sha for c in checked]))).first()
    if clash is None:
        return None
    name = next(c.file.name for c in checked if c.sha == clash.blob_key)
    return Conflict(f"this episode is already stored (episode {clash.id} of session {clash.session_id})", file=name)


def _insert_steps(db: Session, episode_id: int, ep: Episode) -> None:
    t_len = ep.length
    rows = [{
        "episode_id": episode_id, "t": t,
        "action": int(ep.actions[t]) if t < t_len else None,
        "reward": float(ep.rewards[t]) if t < t_len else None,
        "tip_x": float(ep.tip[t, 0]), "tip_y": float(ep.tip[t, 1]),
        "torque": float(ep.torque[t]), "on_path": bool(ep.on_path[t]),
    } for t in range(t_len + 1)]
    db.execute(insert(models.Step), rows)


def ingest_session(db: Session, blobs: BlobStore, journal_dir: Path, meta: SessionCreate,
                   files: list[UploadedFile], limits: Limits, kind: str = "demonstration",
                   ) -> tuple[models.DemoSession, bool]:
    """Validate and store a session; returns (session, created). Nothing is stored unless all of it is."""
    if not files:
        raise InvalidInput("no episode files in the upload", field="files")
    if len(files) > limits.max_files:
        raise TooLarge(f"{len(files)} files, more than the limit of {limits.max_files}")
    checked: list[_Checked] = []
    seen: dict[str, str] = {}
    for f in files:
        if len(f.data) > limits.max_episode_bytes:
            raise TooLarge(f"{len(f.data)} bytes, more than the limit of {limits.max_episode_bytes}", file=f.name)
        sha = sha256_hex(f.data)
        if sha in seen:
            raise InvalidInput(f"same content as {seen[sha]!r}", file=f.name, field="<file>")
        seen[sha] = f.name
        ep = parse_episode(f, limits.max_episode_bytes)
        # The masks stay in the file's bytes (stored as they are): one decoded episode in memory at a time.
        ep.wire = np.empty((0, *ep.image_shape), dtype=bool)
        checked.append(_Checked(f, sha, ep))

    operator = meta.operator or OperatorCreate(anon_id=_resolve(None, checked, "operator_id"))
    _resolve(operator.anon_id, checked, "operator_id")
    phantom_id = _resolve(meta.phantom_id, checked, "phantom_id")
    phantom = db.get(models.Phantom, phantom_id)
    if phantom is None:
        raise InvalidInput(f"phantom {phantom_id!r} is not registered on this server", field="phantom_id",
                           file=checked[0].file.name if meta.phantom_id is None else None)
    for c in checked:
        if c.episode.image_shape != (phantom.height, phantom.width):
            raise InvalidInput(f"image shape {c.episode.image_shape} differs from phantom {phantom_id!r} "
                               f"{(phantom.height, phantom.width)}", file=c.file.name, field="image_shape")
    date = meta.date or _episode_date(checked) or dt.date.today()
    resolved = {"operator": operator.model_dump(), "phantom_id": phantom_id, "date": date.isoformat(),
                "robot": meta.robot, "device": meta.device, "notes": meta.notes, "kind": kind}
    content_hash = sha256_hex(dump_json({"meta": resolved, "files": [c.sha for c in checked]}))

    existing = db.scalar(select(models.DemoSession).where(models.DemoSession.content_hash == content_hash))
    if existing is not None:
        return existing, False
    if (conflict := _clash(db, checked)) is not None:
        raise conflict

    try:
        with blob_batch(blobs, journal_dir, models.committed_reference_check(db.get_bind())) as batch:
            op_row = _get_or_create_operator(db, operator)
            session = models.DemoSession(content_hash=content_hash, kind=kind, operator_id=op_row.id,
                                         phantom_id=phantom_id, date=date, robot=meta.robot,
                                         device=meta.device, notes=meta.notes)
            db.add(session)
            db.flush()
            for i, c in enumerate(checked):
                key = batch.put(c.file.data)
                ep = c.episode
                row = models.Episode(
                    session_id=session.id, index=i, name=PurePosixPath(c.file.name).stem, blob_key=key,
                    operator_id=op_row.id, phantom_id=phantom_id, date=date,
                    outcome=str(ep.meta["outcome"]), success=ep.success, length=ep.length,
                    episode_reward=ep.total_reward, terminated=ep.terminated, truncated=ep.truncated,
                    height=ep.image_shape[0], width=ep.image_shape[1], meta=ep.meta, **stat_columns(ep))
                db.add(row)
                db.flush()
                _insert_steps(db, row.id, ep)
            db.commit()
    except IntegrityError:
        db.rollback()
        # A concurrent upload won the race: an identical one (answer with its ids), or another session
        # with one of these episodes (the same 409 as if it had committed before we looked).
        existing = db.scalar(select(models.DemoSession).where(models.DemoSession.content_hash == content_hash))
        if existing is not None:
            return existing, False
        if (conflict := _clash(db, checked)) is not None:
            raise conflict from None
        raise
    except BaseException:
        db.rollback()
        raise
    db.refresh(session)
    return session, True


def _episode_date(checked: list[_Checked]) -> dt.date | None:
    raw = checked[0].episode.meta.get("date")
    try:
        return dt.date.fromisoformat(str(raw)[:10]) if raw else None
    except ValueError:
        return None


def list_sessions(db: Session, limit: int, offset: int) -> list[models.DemoSession]:
    return list(db.scalars(select(models.DemoSession).order_by(models.DemoSession.id).limit(limit).offset(offset)))


def get_session(db: Session, session_id: int) -> models.DemoSession:
    s = db.get(models.DemoSession, session_id)
    if s is None:
        raise NotFound(f"session {session_id} not found")
    return s
