"""Content-addressed blob store (sha256 keys) on the storage interface (``backend/storage.py``: the local
disk or an object store), and a journal in the database that makes a batch of puts all-or-nothing
together with a database commit.

``with blob_batch(store, journal) as batch: key = batch.put(data); db.commit()`` — if the block raises (the
commit included), the blobs this batch wrote are deleted unless a committed row references them or another
live batch uses them; if the process is killed, its journal rows survive and :meth:`BlobJournal.recover`
deletes those blobs later under the same rule.

Blobs are shared by content, so two uploads may hold the same key at once. The invariant that keeps a
shared blob safe: a key a batch uses is listed in its journal (a row of ``blob_journal``, committed before
the put) until the batch's rows are committed, and the journal is removed only after the commit; so at any
moment a needed blob is journalled or referenced. Deleting checks both, and the check and the delete happen
in one transaction under a database lock that the journalling transaction also takes (PostgreSQL:
``pg_advisory_xact_lock``; SQLite: its write lock, taken by the transaction's first statement) — so a
journal row is either committed before a check (which then sees it and keeps the blob) or after the delete
(and the put that follows it writes the blob again). No file lock: processes that share only the database
and the store (``flock`` does not reach through NFS or an object store) keep the invariant.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

from sqlalchemy import Connection, Engine, delete, func, insert, select, text
from sqlalchemy.orm import Session

from backend.storage import Storage

JOURNAL_LOCK_ID = 0x6361736F67  # "casog": the advisory lock every journal transaction takes on PostgreSQL


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


class BlobStore:
    """Blobs as ``ab/cdef...`` keys (today's ``data/blobs/ab/cdef...`` on the local disk) in a storage."""

    def __init__(self, storage: Storage):
        self.storage = storage

    @staticmethod
    def _key(key: str) -> str:
        if len(key) != 64 or any(c not in "0123456789abcdef" for c in key):
            raise ValueError(f"not a blob key: {key!r}")
        return f"{key[:2]}/{key[2:]}"

    def put(self, data: bytes) -> tuple[str, bool]:
        """Store ``data`` under its sha256; return (key, created) — created is false if it was there."""
        key = sha256_hex(data)
        path = self._key(key)
        if self.storage.exists(path):
            return key, False
        self.storage.put(path, data)
        return key, True

    def get(self, key: str) -> bytes:
        return self.storage.get(self._key(key))

    def open(self, key: str) -> BinaryIO:
        return self.storage.open(self._key(key))

    def exists(self, key: str) -> bool:
        return self.storage.exists(self._key(key))

    def delete(self, key: str) -> None:
        self.storage.delete(self._key(key))

    def keys(self) -> Iterator[str]:
        for path in self.storage.list(""):
            head, _, tail = path.partition("/")
            if len(head) == 2 and len(tail) == 62 and "/" not in tail:
                yield head + tail


class BlobJournal:
    """The ``blob_journal`` table: which batch is storing which key. ``is_referenced(conn, key)`` asks the
    committed rows (``models.blob_referenced``) on the journal's own connection, under its lock."""

    def __init__(self, engine: Engine, is_referenced: Callable[[Connection, str], bool]):
        from backend.models import BlobJournalEntry

        self.engine = engine
        self.table = BlobJournalEntry.__table__
        self.is_referenced = is_referenced

    @contextmanager
    def _locked(self) -> Iterator[Connection]:
        """A transaction that holds the journal lock until it commits."""
        with self.engine.begin() as conn:
            if conn.dialect.name == "postgresql":
                conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": JOURNAL_LOCK_ID})
            else:  # SQLite: a write statement takes the database's write lock (held to the commit)
                conn.execute(delete(self.table).where(text("0 = 1")))
            yield conn

    def note(self, batch: str, key: str) -> None:
        """Journal ``key`` as in use by ``batch``, committed before the blob is put."""
        with self._locked() as conn:
            conn.execute(insert(self.table).values(batch=batch, key=key, created_at=_now()))

    def forget(self, batch: str) -> None:
        """The batch committed: its keys are referenced now (or never were needed)."""
        with self.engine.begin() as conn:
            conn.execute(delete(self.table).where(self.table.c.batch == batch))

    def release(self, store: BlobStore, batch: str, keys: list[str] | None = None) -> list[str]:
        """Delete the blobs of ``batch`` (its journalled keys, or ``keys``) that no committed row references
        and no other batch journals, then its journal; returns the keys deleted."""
        t = self.table
        removed = []
        with self._locked() as conn:
            if keys is None:
                keys = list(conn.scalars(select(t.c.key).where(t.c.batch == batch)))
            for key in dict.fromkeys(keys):
                # the journal before the references: a batch that committed meanwhile is seen in one or
                # the other (its journal goes only after its commit)
                other = conn.scalar(select(t.c.id).where(t.c.key == key, t.c.batch != batch).limit(1))
                if other is None and not self.is_referenced(conn, key) and store.exists(key):
                    store.delete(key)
                    removed.append(key)
            conn.execute(delete(t).where(t.c.batch == batch))
        return removed

    def batches(self, min_age_s: float = 0.0) -> list[str]:
        """Batches whose last journal row is older than ``min_age_s``."""
        t = self.table
        cutoff = _now() - dt.timedelta(seconds=min_age_s)
        with self.engine.connect() as conn:
            return list(conn.scalars(select(t.c.batch).group_by(t.c.batch)
                                     .having(func.max(t.c.created_at) <= cutoff).order_by(t.c.batch)))

    def recover(self, store: BlobStore, min_age_s: float = 0.0) -> list[str]:
        """After a crash: delete the journalled blobs that no database row references; return their keys.

        Batches journalled within ``min_age_s`` are left alone: another process may still be committing them
        (and the blobs they list are kept even when an old batch lists them too)."""
        removed: list[str] = []
        for batch in self.batches(min_age_s):
            removed += self.release(store, batch)
        return removed

    def adopt_files(self, journal_dir: Path) -> int:
        """Take in the ``*.journal`` files that the file journal before this one left (a key a line) as
        batches dated by the file's time, so :meth:`recover` treats them; returns how many."""
        n = 0
        for path in sorted(journal_dir.glob("*.journal")) if journal_dir.is_dir() else []:
            when = dt.datetime.fromtimestamp(path.stat().st_mtime, dt.UTC).replace(tzinfo=None)
            keys = path.read_text().split()
            with self._locked() as conn:
                for key in keys:
                    conn.execute(insert(self.table).values(batch=path.stem[:32], key=key, created_at=when))
            path.unlink()
            n += 1
        return n


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC).replace(tzinfo=None)  # stored naive UTC, as models.UTCDateTime does


class BlobBatch:
    """Puts journalled before they happen; :meth:`rollback` deletes the blobs no one else needs.

    On SQLite, put the blobs before the session's first write where you can: SQLite has one writer, so
    once the batch's own transaction holds the write lock no journal row can be committed apart from it.
    A put after that journals in the batch's transaction instead: no other batch can check or delete
    until it ends, so the invariant holds, but a kill before the commit takes the journal row with it and
    may leave the blob as garbage (never a row without its blob)."""

    def __init__(self, store: BlobStore, journal: BlobJournal, db: Session):
        self.store = store
        self.journal = journal
        self.db = db
        self.id = uuid.uuid4().hex
        self.used: list[str] = []

    def put(self, data: bytes) -> str:
        key = sha256_hex(data)
        # Journal first, even for a blob that exists: it marks the key as in use until our commit (so a
        # concurrent rollback keeps it), and a kill before the commit leaves a trace to clean up.
        if _holds_sqlite_write_lock(self.db):  # the database is ours until the commit (class docstring)
            self.db.execute(insert(self.journal.table).values(batch=self.id, key=key, created_at=_now()))
        else:
            self.journal.note(self.id, key)
        self.store.put(data)  # a no-op when it exists
        self.used.append(key)
        return key

    def rollback(self) -> list[str]:
        """Roll the session back, then delete this batch's blobs that no committed row references and no
        other batch uses."""
        self.db.rollback()
        removed = self.journal.release(self.store, self.id, self.used)
        self.used.clear()
        return removed

    def close(self) -> None:
        self.journal.forget(self.id)


def _holds_sqlite_write_lock(db: Session) -> bool:
    bind = db.get_bind()
    if bind.dialect.name != "sqlite" or not db.in_transaction():
        return False
    return bool(db.connection().connection.dbapi_connection.in_transaction)  # a BEGIN was sent: a write


@contextmanager
def blob_batch(store: BlobStore, journal: BlobJournal, db: Session) -> Iterator[BlobBatch]:
    """Blobs put through the batch, all-or-nothing with ``db``'s commit inside the block."""
    batch = BlobBatch(store, journal, db)
    try:
        yield batch
    except BaseException:
        batch.rollback()
        raise
    batch.close()


def dump_json(obj: object) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()
