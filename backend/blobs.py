"""Content-addressed blob store (sha256 keys) behind one interface, so an object store can replace the
local disk, and a journal that makes a batch of puts all-or-nothing together with a database commit.

``with blob_batch(store, journal_dir, is_referenced) as batch: key = batch.put(data); db.commit()`` — if
the block raises (the commit included), the blobs this batch wrote are deleted unless a committed row
references them or another live batch uses them; if the process is killed, the journal survives and
:func:`recover_journals` deletes those blobs later under the same rule.

Blobs are shared by content, so two uploads may hold the same key at once. The invariant that keeps a
shared blob safe: a key a batch uses is listed in its journal (written before the put) until the batch's
rows are committed, and the journal is removed only after the commit; so at any moment a needed blob is
journalled or referenced. Deleting checks both, and the check and the delete happen under a lock that the
journal-and-put also takes (``journal_dir/.lock``, an ``flock`` shared by threads and processes).
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO, Protocol

from casog.files import atomic_write_bytes


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


class BlobStore(Protocol):
    """What the service needs of a blob store."""

    def put(self, data: bytes) -> tuple[str, bool]:
        """Store ``data`` under its sha256; return (key, created) — created is false if it was there."""

    def get(self, key: str) -> bytes: ...

    def open(self, key: str) -> BinaryIO: ...

    def exists(self, key: str) -> bool: ...

    def delete(self, key: str) -> None: ...

    def keys(self) -> Iterator[str]: ...


class LocalBlobStore:
    """Blobs as files ``root/ab/cdef...`` written atomically (temporary file, fsync, rename)."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    def _path(self, key: str) -> Path:
        if len(key) != 64 or any(c not in "0123456789abcdef" for c in key):
            raise ValueError(f"not a blob key: {key!r}")
        return self.root / key[:2] / key[2:]

    def put(self, data: bytes) -> tuple[str, bool]:
        key = sha256_hex(data)
        path = self._path(key)
        if path.exists():
            return key, False
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(path, data, fsync=True, mode=0o600)
        return key, True

    def get(self, key: str) -> bytes:
        return self._path(key).read_bytes()

    def open(self, key: str) -> BinaryIO:
        return self._path(key).open("rb")

    def exists(self, key: str) -> bool:
        return self._path(key).exists()

    def delete(self, key: str) -> None:
        self._path(key).unlink(missing_ok=True)

    def keys(self) -> Iterator[str]:
        for sub in sorted(self.root.iterdir()):
            if sub.is_dir() and len(sub.name) == 2:
                for f in sorted(sub.iterdir()):
                    if not f.name.startswith("."):
                        yield sub.name + f.name


try:
    import fcntl
except ImportError:  # not POSIX: threads of one process are still serialised
    fcntl = None

_thread_locks: dict[Path, threading.Lock] = {}
_thread_locks_guard = threading.Lock()


@contextmanager
def journal_lock(journal_dir: Path) -> Iterator[None]:
    """Exclusive across threads and processes sharing ``journal_dir`` (an ``flock`` on ``.lock``)."""
    journal_dir.mkdir(parents=True, exist_ok=True)
    with _thread_locks_guard:
        tlock = _thread_locks.setdefault(journal_dir.resolve(), threading.Lock())
    with tlock:
        if fcntl is None:
            yield
            return
        with (journal_dir / ".lock").open("a") as f:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f.fileno(), fcntl.LOCK_UN)


def _journalled_keys(journal_dir: Path, exclude: Path | None = None) -> set[str]:
    """Keys listed by the journals in ``journal_dir`` (other than ``exclude``): blobs in use right now."""
    keys: set[str] = set()
    for journal in journal_dir.glob("*.journal"):
        if journal != exclude:
            try:
                keys.update(journal.read_text().split())
            except FileNotFoundError:  # its batch finished meanwhile
                pass
    return keys


def _delete_unused(store: BlobStore, keys: list[str], journal_dir: Path, journal: Path,
                   is_referenced: Callable[[str], bool]) -> list[str]:
    """Delete the ``keys`` that no committed row references and no other journal lists; call under the lock."""
    in_use = _journalled_keys(journal_dir, exclude=journal)
    removed = []
    for key in dict.fromkeys(keys):
        if key not in in_use and store.exists(key) and not is_referenced(key):
            store.delete(key)
            removed.append(key)
    return removed


class BlobBatch:
    """Puts journalled before they happen; :meth:`rollback` deletes the blobs no one else needs."""

    def __init__(self, store: BlobStore, journal: Path, is_referenced: Callable[[str], bool]):
        self.store = store
        self.journal = journal
        self.is_referenced = is_referenced
        self.used: list[str] = []

    def put(self, data: bytes) -> str:
        key = sha256_hex(data)
        with journal_lock(self.journal.parent):
            # Journal first, even for a blob that exists: it marks the key as in use until our commit (so
            # a concurrent rollback keeps it), and a kill before the commit leaves a trace to clean up.
            with self.journal.open("a") as f:
                f.write(key + "\n")
                f.flush()
                os.fsync(f.fileno())
            self.store.put(data)  # a no-op when it exists
        self.used.append(key)
        return key

    def rollback(self) -> list[str]:
        """Delete this batch's blobs that no committed row references and no other batch uses."""
        with journal_lock(self.journal.parent):
            removed = _delete_unused(self.store, self.used, self.journal.parent, self.journal, self.is_referenced)
            self.journal.unlink(missing_ok=True)
        self.used.clear()
        return removed

    def close(self) -> None:
        self.journal.unlink(missing_ok=True)


@contextmanager
def blob_batch(store: BlobStore, journal_dir: Path, is_referenced: Callable[[str], bool]) -> Iterator[BlobBatch]:
    """``is_referenced(key)`` must look at committed rows only (a fresh session, not the failing one)."""
    journal_dir.mkdir(parents=True, exist_ok=True)
    batch = BlobBatch(store, journal_dir / f"{uuid.uuid4().hex}.journal", is_referenced)
    try:
        yield batch
    except BaseException:
        batch.rollback()
        raise
    batch.close()


def recover_journals(store: BlobStore, journal_dir: Path, is_referenced: Callable[[str], bool],
                     min_age_s: float = 0.0) -> list[str]:
    """After a crash: delete the journalled blobs that no database row references; return their keys.

    Journals younger than ``min_age_s`` are left alone: another process may still be committing them
    (and the blobs they list are kept even when an old journal lists them too).
    """
    removed: list[str] = []
    if not journal_dir.is_dir():
        return removed
    now = time.time()
    for journal in sorted(journal_dir.glob("*.journal")):
        try:
            if now - journal.stat().st_mtime < min_age_s:
                continue
        except FileNotFoundError:
            continue
        with journal_lock(journal_dir):
            try:
                keys = journal.read_text().split()
            except FileNotFoundError:
                continue
            removed += _delete_unused(store, keys, journal_dir, journal, is_referenced)
            journal.unlink(missing_ok=True)
    return removed


def dump_json(obj: object) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()
