"""Zip archives from the network, unpacked member by member to disk, every size bounded before it is
allocated; and the service's temporary folders, under the data folder.

One implementation for both doors that take a zip: ``POST /sessions`` (an archive of ``.npz`` files,
:func:`unpack` with ``flat=True``, each member parsed as soon as it is on disk) and ``POST /imports``
(a LeRobot or Minari dataset folder, unpacked whole before the library reads it). What is checked, in
this order, each refusal naming the member at fault:

1. the end-of-central-directory record: the member count and the directory's size, before
   :class:`zipfile.ZipFile` reads the directory into memory;
2. each member's name (no absolute path, no ``..``, no backslash, at most :data:`MAX_NAME_BYTES` a
   component and :data:`MAX_PATH_BYTES` in all, no name twice, no file where another member needs a
   folder) and declared size (each, and their sum);
3. while a member is copied, its real size (a member whose data runs past its declared size is cut
   off) and its CRC-32: a bad CRC, a truncated or undecodable member is a 422 naming it.

Temporary folders (:func:`workdir`) live in ``<data>/tmp``: a process killed during an export or an
import leaves its folder there, in the data folder, and the next start removes it (:func:`sweep`).
Nothing goes to the system temp folder. Error messages name members by their name in the archive,
never by a path on the server.
"""

from __future__ import annotations

import errno
import os
import shutil
import struct
import tempfile
import time
import zipfile
import zlib
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import BinaryIO

from backend.errors import InvalidInput, TooLarge

TMP_DIR = "tmp"
MAX_NAME_BYTES = 255
"""A path component's length on Linux, macOS and Windows file systems."""
MAX_PATH_BYTES = 1024
CHUNK = 1 << 20
_EOCD = struct.Struct("<4s4H2LH")  # end of central directory: sig, disk, cd disk, entries here, entries, size, offset, comment
_ZIP64_LOCATOR = struct.Struct("<4sLQL")
_ZIP64_EOCD = struct.Struct("<4sQ2H2L4Q")
_CD_ENTRY_MAX = 46 + 3 * 65535  # a central-directory entry with the longest name, extra field and comment
_DISK_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EIO}
_READ_ERRORS = (zipfile.BadZipFile, zlib.error, EOFError, OSError, NotImplementedError, RuntimeError, ValueError,
                struct.error)


@dataclass(frozen=True)
class ArchiveLimits:
    max_members: int
    """files in the archive (folders are not counted)"""
    max_member_bytes: int
    """one member unpacked"""
    max_total_bytes: int
    """all members unpacked"""


# ------------------------------------------------------------------------------ temporary folders
def tmp_root(data_dir: Path) -> Path:
    """``<data>/tmp``: where exports and imports write their temporary files."""
    return Path(data_dir) / TMP_DIR


def new_workdir(data_dir: Path, prefix: str) -> Path:
    """A new folder under ``<data>/tmp`` (``prefix-XXXXXXXX``) that the caller removes."""
    root = tmp_root(data_dir)
    root.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f"{prefix}-", dir=root))


@contextmanager
def workdir(data_dir: Path, prefix: str) -> Iterator[Path]:
    """:func:`new_workdir`, removed on the way out (a kill leaves it to :func:`sweep`)."""
    path = new_workdir(data_dir, prefix)
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


def sweep(data_dir: Path, min_age_s: float = 0.0) -> list[str]:
    """Remove what killed exports and imports left in ``<data>/tmp``: every entry at least ``min_age_s``
    old (processes that share the data folder may be using the younger ones). Returns the names removed."""
    root = tmp_root(data_dir)
    if not root.is_dir():
        return []
    removed = []
    now = time.time()
    for p in root.iterdir():
        try:
            if now - p.lstat().st_mtime < min_age_s:
                continue
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
        except FileNotFoundError:
            continue
        removed.append(p.name)
    return removed


# ------------------------------------------------------------------------------------------ zips
def _shown(name: str, limit: int = 80) -> str:
    return name if len(name) <= limit else name[: limit - 1] + "…"


def _directory_size(f: BinaryIO, what: str) -> tuple[int, int]:
    """(member count, central directory bytes) from the end records, before anything else is read."""
    f.seek(0, os.SEEK_END)
    size = f.tell()
    tail_len = min(size, _EOCD.size + 65535)
    f.seek(size - tail_len)
    tail = f.read(tail_len)
    at = tail.rfind(b"PK\x05\x06")
    if at < 0 or len(tail) - at < _EOCD.size:
        raise InvalidInput("not a zip archive (no end-of-central-directory record: not a zip, or cut off)",
                           file=what, field="archive")
    _, _, _, _, entries, cd_size, _, _ = _EOCD.unpack(tail[at: at + _EOCD.size])
    if (entries == 0xFFFF or cd_size == 0xFFFFFFFF) and at >= _ZIP64_LOCATOR.size:
        sig, _, z64_at, _ = _ZIP64_LOCATOR.unpack(tail[at - _ZIP64_LOCATOR.size: at])
        if sig == b"PK\x06\x07" and z64_at + _ZIP64_EOCD.size <= size:
            f.seek(z64_at)
            rec = f.read(_ZIP64_EOCD.size)
            if rec[:4] == b"PK\x06\x06":
                fields = _ZIP64_EOCD.unpack(rec)
                entries, cd_size = fields[7], fields[8]
    f.seek(0)
    return entries, cd_size


def open_zip(f: BinaryIO, limits: ArchiveLimits, what: str) -> zipfile.ZipFile:
    """A :class:`zipfile.ZipFile` on ``f`` once its end records say it has at most ``limits.max_members``
    entries (the directory, folders included, may hold twice as many) in a directory of bounded size."""
    entries, cd_size = _directory_size(f, what)
    if entries > 2 * limits.max_members or cd_size > 2 * limits.max_members * _CD_ENTRY_MAX:
        raise TooLarge(f"the archive lists {entries} entries in a {cd_size}-byte directory, more than the limit "
                       f"of {limits.max_members} files", file=what, field="archive")
    try:
        return zipfile.ZipFile(f)
    except _READ_ERRORS as e:
        raise InvalidInput(f"not a readable zip archive ({e})", file=what, field="archive") from None


def check_names(infos: list[zipfile.ZipInfo]) -> None:
    """Refuse names that would leave the folder, not fit a file system, repeat, or clash (a member that
    is a file where another needs a folder). Every check before anything is written."""
    files: set[tuple[str, ...]] = set()
    folders: set[tuple[str, ...]] = set()
    for info in infos:
        raw = info.filename
        name = PurePosixPath(raw)
        bad = None
        if name.is_absolute() or ".." in name.parts or "\\" in raw or "\x00" in raw or not name.parts:
            bad = "would leave the dataset folder"
        elif len(raw.encode()) > MAX_PATH_BYTES:
            bad = f"is {len(raw.encode())} bytes long, more than {MAX_PATH_BYTES}"
        elif any(len(p.encode()) > MAX_NAME_BYTES for p in name.parts):
            longest = max(len(p.encode()) for p in name.parts)
            bad = f"has a {longest}-byte file or folder name, more than {MAX_NAME_BYTES}"
        if bad:
            raise InvalidInput(f"archive member {_shown(raw)!r} {bad}", file=_shown(raw), field="archive")
        parts = name.parts
        parents = {parts[:i] for i in range(1, len(parts))}
        if info.is_dir():
            parents.add(parts)
        else:
            if parts in files:
                raise InvalidInput(f"archive member {_shown(raw)!r} appears twice", file=_shown(raw), field="archive")
            if parts in folders:
                raise InvalidInput(f"archive member {_shown(raw)!r} is a file, and another member needs it to "
                                   "be a folder", file=_shown(raw), field="archive")
            files.add(parts)
        clash = next((p for p in parents if p in files), None)
        if clash is not None:
            raise InvalidInput(f"archive member {_shown(raw)!r} needs {'/'.join(clash)!r} to be a folder, but "
                               "it is a file in the archive", file=_shown(raw), field="archive")
        folders |= parents


def check_sizes(infos: list[zipfile.ZipInfo], limits: ArchiveLimits, what: str) -> None:
    """The members' declared sizes: their count, each, and their sum (before a byte is unpacked)."""
    if len(infos) > limits.max_members:
        raise TooLarge(f"{len(infos)} files in the archive, more than the limit of {limits.max_members}",
                       file=what, field="archive")
    total = 0
    for info in infos:
        if info.file_size > limits.max_member_bytes:
            raise TooLarge(f"archive member {_shown(info.filename)!r} unpacks to {info.file_size} bytes, more "
                           f"than the limit of {limits.max_member_bytes}", file=_shown(info.filename),
                           field="archive")
        total += info.file_size
        if total > limits.max_total_bytes:
            raise TooLarge(f"the archive unpacks to more than {limits.max_total_bytes} bytes (at member "
                           f"{_shown(info.filename)!r})", file=_shown(info.filename), field="archive")


def extract(zf: zipfile.ZipFile, info: zipfile.ZipInfo, target: Path,
            head: Callable[[str, bytes], None] | None = None) -> None:
    """Copy one member to ``target`` in 1 MiB pieces, no more than it declares; its CRC-32 is checked
    at its end (by :mod:`zipfile`). A member that cannot be read whole is a 422 naming it. ``head``
    (name, first bytes) may refuse the member from its first piece, before the rest is unpacked."""
    shown = _shown(info.filename)
    try:
        with zf.open(info) as src, open(target, "wb") as out:
            copied = 0
            while chunk := src.read(CHUNK):
                if head is not None and copied == 0:
                    head(info.filename, chunk)
                copied += len(chunk)
                if copied > info.file_size:
                    raise TooLarge(f"archive member {shown!r} holds more data than it declares ({info.file_size} "
                                   "bytes)", file=shown, field="archive")
                out.write(chunk)
    except (TooLarge, InvalidInput):
        raise
    except OSError as e:
        if e.errno in _DISK_ERRNOS:
            raise  # the server's own disk (full, read-only): not the client's fault
        raise InvalidInput(f"archive member {shown!r} is unreadable ({e.strerror or e})", file=shown,
                           field="archive") from None
    except _READ_ERRORS as e:
        raise InvalidInput(f"archive member {shown!r} is unreadable ({type(e).__name__}: {e})", file=shown,
                           field="archive") from None


def unpack(f: BinaryIO, dest: Path, limits: ArchiveLimits, what: str = "archive", *,
           select: Callable[[zipfile.ZipInfo], bool] | None = None, flat: bool = False,
           head: Callable[[str, bytes], None] | None = None) -> Iterator[tuple[str, Path]]:
    """Unpack the zip ``f`` into ``dest`` member by member, yielding (its name in the archive, its path)
    as each is written (a caller may check it before the next is unpacked). ``select``: the members
    wanted (the others are neither checked for size nor written); ``flat``: each written as
    ``dest/<index>`` rather than under its name; ``head``: see :func:`extract`. Names, count and declared
    sizes are all checked before the first member is unpacked."""
    with open_zip(f, limits, what) as zf:
        infos = zf.infolist()
        check_names(infos)
        files = [i for i in infos if not i.is_dir() and (select is None or select(i))]
        check_sizes(files, limits, what)
        for k, info in enumerate(files):
            target = dest / f"{k:06d}" if flat else dest.joinpath(*PurePosixPath(info.filename).parts)
            target.parent.mkdir(parents=True, exist_ok=True)
            extract(zf, info, target, head)
            yield info.filename, target
