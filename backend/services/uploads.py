"""Storing a session of episodes: checked with the library's rules, then stored all or nothing.

Two doors, one store. An upload's files are bounded and parsed at the edge (:func:`parse_upload`, the
library's :func:`casog.data.episode.episode_from_npz`); episodes built in this process — teleoperation,
a served delivery, the demo seed — are checked as objects (:func:`check_episodes`, the library's
:func:`casog.data.episode.check_episode`, the same rules field by field) and never pass through bytes to
be parsed again. Both give :class:`CheckedEpisode` objects that :func:`ingest` stores: the session's own
rules (operator, phantom, image shape, duplicates) and the rows are written once, for both.

An upload's parts never sit in memory together: :func:`spool` copies each file part, or unpacks each
``.npz`` member of an archive (:mod:`backend.services.archives`: count, names and declared sizes first,
real sizes and CRCs while copying), into a folder of ``<data>/tmp``, and :func:`parse_upload` parses each
file before the next is unpacked; the stored bytes are read back from there one episode at a time. All
of it runs in a worker thread behind the ingest slot (``backend/api/routes/sessions.py``).

The session is idempotent by content hash: the same metadata with the same episodes returns the stored
ids (an episode's ``.npz`` is the same bytes each time it is written, :func:`casog.data.episode.episode_bytes`).
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import hashlib
import io
import math
import zipfile
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import BinaryIO, NamedTuple

import numpy as np
from sqlalchemy import insert, select
from sqlalchemy.dialects.postgresql import insert as pg_insert
from sqlalchemy.dialects.sqlite import insert as sqlite_insert
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from backend import models
from backend.blobs import BlobJournal, BlobStore, blob_batch, dump_json, sha256_hex
from backend.errors import Conflict, InvalidInput, NotFound, TooLarge
from backend.schemas.operators import OperatorCreate
from backend.schemas.sessions import SessionCreate
from backend.services import archives
from backend.services.people import Who
from casog.data.episode import Episode, EpisodeFormatError, check_episode, episode_bytes, episode_from_npz
from casog.data.stats import episode_stats


class Stored(NamedTuple):
    """What storing a session gives: the session, and whether this call stored it (False: the same
    content was stored before, and this is that session)."""

    session: models.DemoSession
    created: bool


@dataclass
class UploadedFile:
    """One episode file of an upload: its bytes, or the file on disk that holds them (an upload's parts
    and archive members are spooled to ``<data>/tmp``, :func:`spool`, never held in memory all at once)."""

    name: str
    data: bytes = b""
    path: Path | None = None

    @property
    def size(self) -> int:
        return self.path.stat().st_size if self.path is not None else len(self.data)

    def open(self) -> BinaryIO:
        return open(self.path, "rb") if self.path is not None else io.BytesIO(self.data)

    def read(self) -> bytes:
        return self.path.read_bytes() if self.path is not None else self.data

    def sha256(self) -> str:
        if self.path is None:
            return sha256_hex(self.data)
        h = hashlib.sha256()
        with open(self.path, "rb") as f:
            while chunk := f.read(1 << 20):
                h.update(chunk)
        return h.hexdigest()


@dataclass(frozen=True)
class Limits:
    max_episode_bytes: int
    max_files: int
    max_total_bytes: int


@dataclass(frozen=True)
class CheckedEpisode:
    """One episode that passed the library's rules, ready for :func:`ingest`: made by :func:`parse_upload`
    or :func:`check_episodes`, never by hand."""

    name: str
    """The file name errors and the episode row's name come from (``<name>.npz``)."""
    data: bytes | Path
    """The episode's ``.npz``, stored as its blob: its bytes, or the file that holds them (an upload)."""
    sha: str
    """``sha256`` of ``data``: the blob key."""
    episode: Episode
    """The checked episode without its masks (``wire`` is (0, H, W)): they stay in ``data``."""

    def read(self) -> bytes:
        return self.data.read_bytes() if isinstance(self.data, Path) else self.data


def _is_episode_member(info: zipfile.ZipInfo) -> bool:
    return info.filename.endswith(".npz") and not PurePosixPath(info.filename).name.startswith(".")


def spool(parts: Sequence[tuple[str, str, BinaryIO]], dest: Path, limits: Limits) -> Iterator[UploadedFile]:
    """An upload's file parts as files under ``dest`` (a folder of ``<data>/tmp``), one at a time: each
    ``("files", name, f)`` copied, each ``("archive", name, f)`` a zip whose ``*.npz`` members are unpacked
    one by one (:func:`backend.services.archives.unpack`: count, names and declared sizes checked first,
    real sizes and CRCs while unpacking). Runs in a worker thread: nothing here is for the event loop."""
    member_limits = archives.ArchiveLimits(limits.max_files, limits.max_episode_bytes, limits.max_total_bytes)
    for k, (key, name, f) in enumerate(parts):
        if key == "archive":
            folder = dest / f"archive-{k}"
            folder.mkdir()
            for member, path in archives.unpack(f, folder, member_limits, name, select=_is_episode_member, flat=True,
                                                head=check_npz_head):
                yield UploadedFile(member, path=path)
            continue
        path = dest / f"file-{k}"
        with open(path, "wb") as out:
            copied = 0
            while chunk := f.read(1 << 20):
                copied += len(chunk)
                if copied > limits.max_episode_bytes:
                    raise TooLarge(f"more than the limit of {limits.max_episode_bytes} bytes", file=name)
                out.write(chunk)
        yield UploadedFile(name, path=path)


ZIP_MAGIC = b"PK\x03\x04"
NPY_HEADER_MAX = 10_000  # numpy's own bound on an .npy header
NPZ_MAX_MEMBERS = 64  # an episode has 9 arrays; a directory of a million members is a bomb of its own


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
    with f.open() as fh:
        check_npz_head(f.name, fh.read(16))
        _check_npz_members(f, fh, max_unpacked)


def check_npz_head(name: str, head: bytes) -> None:
    """An episode file starts as a zip does (an archive's member is refused from its first piece)."""
    if not head.startswith(ZIP_MAGIC):
        head = head[:16]
        raise InvalidInput(f"not an .npz archive: an episode file is a zip of .npy arrays (np.savez), "
                           f"this one starts with {head!r}" if head else "the file is empty",
                           file=name, field="<file>")


def _check_npz_members(f: UploadedFile, fh: BinaryIO, max_unpacked: int) -> None:
    try:
        zf = archives.open_zip(fh, archives.ArchiveLimits(NPZ_MAX_MEMBERS, max_unpacked, max_unpacked), f.name)
    except InvalidInput as e:
        raise InvalidInput(f"not a readable .npz archive ({e.message})", file=f.name, field="<file>") from None
    except TooLarge as e:
        raise TooLarge(f"not an episode file: {e.message}", file=f.name, field="<file>") from None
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
        with f.open() as fh, np.load(fh, allow_pickle=False) as z:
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


def _resolve(meta_value: str | None, checked: list[CheckedEpisode], key: str) -> str:
    """The session's operator/phantom: the metadata's, which every episode must match, or the episodes'."""
    for c in checked:
        v = str(c.episode.meta[key])
        if meta_value is None:
            meta_value = v
        elif v != meta_value:
            raise InvalidInput(f"episode names {v!r} but the session is {meta_value!r}",
                               file=c.name, field=f"meta.{key}")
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


def _clash(db: Session, checked: list[CheckedEpisode]) -> Conflict | None:
    """A conflict if one of these episode files is stored already (in another session)."""
    clash = db.scalars(select(models.Episode).where(models.Episode.blob_key.in_([c.sha for c in checked]))).first()
    if clash is None:
        return None
    name = next(c.name for c in checked if c.sha == clash.blob_key)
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


def _bound_count(n: int, limits: Limits) -> None:
    if not n:
        raise InvalidInput("no episode files in the upload", field="files")
    if n > limits.max_files:
        raise TooLarge(f"{n} files, more than the limit of {limits.max_files}")


def _bound_bytes(f: UploadedFile, limits: Limits, seen: dict[str, str]) -> str:
    """Bound an episode's stored bytes and refuse a second copy in one session; returns their ``sha256``."""
    name, size = f.name, f.size
    if size > limits.max_episode_bytes:
        raise TooLarge(f"{size} bytes, more than the limit of {limits.max_episode_bytes}", file=name)
    sha = f.sha256()
    if sha in seen:
        raise InvalidInput(f"same content as {seen[sha]!r}", file=name, field="<file>")
    seen[sha] = name
    return sha


def _without_masks(ep: Episode) -> Episode:
    """The masks stay in the stored bytes: one decoded episode in memory at a time."""
    return dataclasses.replace(ep, wire=np.empty((0, *ep.image_shape), dtype=bool))


def parse_upload(files: Iterable[UploadedFile], limits: Limits) -> list[CheckedEpisode]:
    """The edge: bound an upload's files and parse each with the library; errors name the file and field.
    ``files`` may be a generator (:func:`spool`): each file is parsed before the next is unpacked."""
    if isinstance(files, Sequence):
        _bound_count(len(files), limits)
    seen: dict[str, str] = {}
    out = []
    for f in files:
        _bound_count(len(out) + 1, limits)
        sha = _bound_bytes(f, limits, seen)  # before the file is parsed
        data = f.path if f.path is not None else f.data
        out.append(CheckedEpisode(f.name, data, sha, _without_masks(parse_episode(f, limits.max_episode_bytes))))
    _bound_count(len(out), limits)
    return out


def check_episodes(episodes: Sequence[Episode], names: Sequence[str], limits: Limits) -> list[CheckedEpisode]:
    """Episodes built in this process, each with its file name (``<name>.npz``): checked with the library's
    rules (:func:`casog.data.episode.check_episode`, the ones a file passes) and written once, as the blob
    to store. The same limits as an upload's; errors name the file and field as an upload's do."""
    if len(names) != len(episodes):
        raise ValueError(f"{len(names)} names for {len(episodes)} episodes")
    _bound_count(len(episodes), limits)
    seen: dict[str, str] = {}
    out = []
    for name, ep in zip(names, episodes, strict=True):
        try:
            ep = check_episode(ep, name)
        except EpisodeFormatError as e:
            raise InvalidInput(e.problem, file=name, field=e.field) from None
        data = episode_bytes(ep)
        out.append(CheckedEpisode(name, data, _bound_bytes(UploadedFile(name, data), limits, seen), _without_masks(ep)))
    return out


def ingest_session(db: Session, blobs: BlobStore, journal: BlobJournal, meta: SessionCreate,
                   files: Iterable[UploadedFile], limits: Limits, kind: str = "demonstration",
                   by: Who | None = None) -> Stored:
    """An upload: :func:`parse_upload`, then :func:`ingest`."""
    return ingest(db, blobs, journal, meta, parse_upload(files, limits), kind, by=by)


def ingest_episodes(db: Session, blobs: BlobStore, journal: BlobJournal, meta: SessionCreate,
                    episodes: Sequence[Episode], names: Sequence[str], limits: Limits,
                    kind: str = "demonstration", start: tuple[int, int] | None = None,
                    by: Who | None = None) -> Stored:
    """Episodes built in this process (teleoperation, a served delivery, the demo seed, an import), each
    with its file name: :func:`check_episodes`, then :func:`ingest` — no bytes parsed back. ``start``: see
    :func:`ingest`."""
    return ingest(db, blobs, journal, meta, check_episodes(episodes, names, limits), kind, start=start, by=by)


def ingest(db: Session, blobs: BlobStore, journal: BlobJournal, meta: SessionCreate, checked: list[CheckedEpisode],
           kind: str = "demonstration", start: tuple[int, int] | None = None, by: Who | None = None) -> Stored:
    """Store a session of checked episodes; returns (session, created). Nothing is stored unless all of it is.

    The session's rules are checked here, for every door: one operator and one phantom (the metadata's,
    which every episode must name, or the episodes'), a registered phantom of the episodes' image shape.
    ``start``: (episode id, step) of the stored state a demonstration began at (teleoperation's
    "Demonstrate here", checked by ``teleop.start_of``), kept on its episode rows. ``by``: who stores it
    (``people.who``; kept on the session, not part of its content: the same files from someone else are
    the same session)."""
    if not checked:  # parse_upload and check_episodes refuse an empty session (422) before this
        raise ValueError("ingest needs at least one checked episode")
    operator = meta.operator or OperatorCreate(anon_id=_resolve(None, checked, "operator_id"))
    _resolve(operator.anon_id, checked, "operator_id")
    phantom_id = _resolve(meta.phantom_id, checked, "phantom_id")
    phantom = db.get(models.Phantom, phantom_id)
    if phantom is None:
        raise InvalidInput(f"phantom {phantom_id!r} is not registered on this server", field="phantom_id",
                           file=checked[0].name if meta.phantom_id is None else None)
    for c in checked:
        if c.episode.image_shape != (phantom.height, phantom.width):
            raise InvalidInput(f"image shape {c.episode.image_shape} differs from phantom {phantom_id!r} "
                               f"{(phantom.height, phantom.width)}", file=c.name, field="image_shape")
    date = meta.date or _episode_date(checked) or dt.date.today()
    resolved = {"operator": operator.model_dump(), "phantom_id": phantom_id, "date": date.isoformat(),
                "robot": meta.robot, "device": meta.device, "notes": meta.notes, "kind": kind}
    content_hash = sha256_hex(dump_json({"meta": resolved, "files": [c.sha for c in checked]}))

    existing = db.scalar(select(models.DemoSession).where(models.DemoSession.content_hash == content_hash))
    if existing is not None:
        return Stored(existing, False)
    if (conflict := _clash(db, checked)) is not None:
        raise conflict

    try:
        with blob_batch(blobs, journal, db) as batch:
            # Every blob before the first row (one episode's bytes in memory at a time): on SQLite, the
            # journal's rows are then committed on their own, so a kill leaves them to recover (blobs.py).
            keys = [batch.put(c.read()) for c in checked]
            op_row = _get_or_create_operator(db, operator)
            session = models.DemoSession(content_hash=content_hash, kind=kind, operator_id=op_row.id,
                                         phantom_id=phantom_id, date=date, robot=meta.robot,
                                         device=meta.device, notes=meta.notes,
                                         uploaded_by=None if by is None else by.name,
                                         uploaded_by_person_id=None if by is None else by.person_id)
            db.add(session)
            db.flush()
            for i, (c, key) in enumerate(zip(checked, keys, strict=True)):
                ep = c.episode
                row = models.Episode(
                    session_id=session.id, index=i, name=PurePosixPath(c.name).stem, blob_key=key,
                    operator_id=op_row.id, phantom_id=phantom_id, date=date,
                    outcome=str(ep.meta["outcome"]), success=ep.success, length=ep.length,
                    episode_reward=ep.total_reward, terminated=ep.terminated, truncated=ep.truncated,
                    height=ep.image_shape[0], width=ep.image_shape[1], meta=ep.meta, **stat_columns(ep),
                    start_episode_id=start[0] if start else None, start_t=start[1] if start else None)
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
            return Stored(existing, False)
        if (conflict := _clash(db, checked)) is not None:
            raise conflict from None
        raise
    except BaseException:
        db.rollback()
        raise
    db.refresh(session)
    return Stored(session, True)


def _episode_date(checked: list[CheckedEpisode]) -> dt.date | None:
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
