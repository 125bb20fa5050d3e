"""Content-addressed blob store (sha256 keys) behind one interface, so an object store can replace the
local disk, and a journal that makes a batch of puts all-or-nothing together with a database commit.

``with blob_batch(store, journal_dir) as batch: key = batch.put(data); db.commit()`` — if the block raises
(the commit included), the blobs this batch created are deleted; if the process is killed, the journal
survives and :func:`recover_journals` deletes those blobs that no row references.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO, Protocol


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
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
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


class BlobBatch:
    """Puts journalled before they happen; :meth:`rollback` deletes the blobs this batch created."""

    def __init__(self, store: BlobStore, journal: Path):
        self.store = store
        self.journal = journal
        self.created: list[str] = []

    def put(self, data: bytes) -> str:
        key = sha256_hex(data)
        if self.store.exists(key):
            return key
        # Journal first: a kill between the put and the commit must leave a trace to clean up.
        with self.journal.open("a") as f:
            f.write(key + "\n")
            f.flush()
            os.fsync(f.fileno())
        key, created = self.store.put(data)
        if created:
            self.created.append(key)
        return key

    def rollback(self) -> None:
        for key in self.created:
            self.store.delete(key)
        self.created.clear()
        self.journal.unlink(missing_ok=True)

    def close(self) -> None:
        self.journal.unlink(missing_ok=True)


@contextmanager
def blob_batch(store: BlobStore, journal_dir: Path) -> Iterator[BlobBatch]:
    journal_dir.mkdir(parents=True, exist_ok=True)
    batch = BlobBatch(store, journal_dir / f"{uuid.uuid4().hex}.journal")
    try:
        yield batch
    except BaseException:
        batch.rollback()
        raise
    batch.close()


def recover_journals(store: BlobStore, journal_dir: Path, is_referenced: Callable[[str], bool],
                     min_age_s: float = 0.0) -> list[str]:
    """After a crash: delete the journalled blobs that no database row references; return their keys.

    Journals younger than ``min_age_s`` are left alone: another process may still be committing them.
    """
    removed: list[str] = []
    if not journal_dir.is_dir():
        return removed
    now = time.time()
    for journal in sorted(journal_dir.glob("*.journal")):
        if now - journal.stat().st_mtime < min_age_s:
            continue
        for key in journal.read_text().split():
            if store.exists(key) and not is_referenced(key):
                store.delete(key)
                removed.append(key)
        journal.unlink()
    return removed


def dump_json(obj: object) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()
