"""The blob journal in the database (``backend/blobs.py``): a batch of puts is all-or-nothing with the commit
of the rows that name them, on both databases and both storages, without a file lock — concurrent batches
sharing a key, a failed commit, and a process killed with SIGKILL mid-batch followed by recovery."""

from __future__ import annotations

import datetime as dt
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import func, select, update

from backend import models
from backend.blobs import blob_batch, sha256_hex
from backend.runtime import Runtime
from tests.backend.conftest import make_settings


@pytest.fixture
def rt(db_url: str, tmp_path: Path, storage_url: str) -> Iterator[Runtime]:
    runtime = Runtime(make_settings(db_url, tmp_path, storage_url=storage_url))
    yield runtime
    runtime.close()


def journalled(rt: Runtime) -> int:
    with rt.sessions() as db:
        return db.scalar(select(func.count()).select_from(models.BlobJournalEntry))


def register(db, batch, name: str, weights: bytes, config: bytes) -> None:
    """A model row that names two blobs: what ``registry.register`` stores."""
    db.add(models.Model(name=name, version=1, algorithm="casog", checkpoint_blob=batch.put(weights),
                        config_blob=batch.put(config), config={}, metrics={}))
    db.commit()


def test_a_failed_commit_takes_its_own_blobs_and_keeps_the_shared_one(rt: Runtime) -> None:
    shared = b"config shared by both"
    with rt.sessions() as db, blob_batch(rt.blobs, rt.journal, db) as batch:
        register(db, batch, "a", b"weights a", shared)
    with pytest.raises(Exception) as err, rt.sessions() as db, blob_batch(rt.blobs, rt.journal, db) as batch:
        register(db, batch, "a", b"weights b", shared)  # the same (name, version): the commit fails
    assert "unique" in str(err.value).lower() or "duplicate" in str(err.value).lower()
    assert rt.blobs.exists(sha256_hex(shared)) and rt.blobs.exists(sha256_hex(b"weights a"))
    assert not rt.blobs.exists(sha256_hex(b"weights b"))
    assert journalled(rt) == 0


def test_concurrent_batches_sharing_keys_lose_nothing_and_leave_nothing(rt: Runtime) -> None:
    """Eight batches at once over three shared blobs, every other one failing after its puts: each committed
    row's blobs are there, and no blob is left that no row names."""
    shared = [f"shared {i}".encode() for i in range(3)]
    start = threading.Barrier(8)
    errors: list[BaseException] = []

    class Fail(Exception):
        pass

    def one(i: int) -> None:
        start.wait()
        try:
            with rt.sessions() as db, blob_batch(rt.blobs, rt.journal, db) as batch:
                keys = [batch.put(shared[(i + j) % 3]) for j in range(2)]
                time.sleep(0.01 * (i % 3))  # interleave the rollbacks with the other batches' puts
                if i % 2:
                    raise Fail
                db.add(models.Model(name=f"m{i}", version=1, algorithm="casog", checkpoint_blob=keys[0],
                                    config_blob=keys[1], config={}, metrics={}))
                db.commit()
        except Fail:
            pass
        except BaseException as e:  # noqa: BLE001
            errors.append(e)

    threads = [threading.Thread(target=one, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    with rt.sessions() as db:
        named = set(db.scalars(select(models.Model.checkpoint_blob))) | set(db.scalars(select(models.Model.config_blob)))
    assert set(rt.blobs.keys()) == named == {sha256_hex(s) for s in shared}
    assert journalled(rt) == 0


KILLED = textwrap.dedent("""
    import sys, time
    from backend.blobs import blob_batch
    from backend.runtime import Runtime
    from backend.settings import Settings
    rt = Runtime(Settings.model_validate_json(sys.argv[1]))
    with rt.sessions() as db, blob_batch(rt.blobs, rt.journal, db) as batch:
        batch.put(b"only the killed batch")
        batch.put(b"shared with a live batch")
        print("put", flush=True)
        time.sleep(600)  # killed here: blobs written, journal committed, no rows
""")


def test_a_batch_killed_mid_way_is_recovered(rt: Runtime) -> None:
    """SIGKILL after the puts, before the commit: the journal rows survive the process; recovery deletes
    the blob only the dead batch used and keeps the one a live batch journals — and a recovery that
    leaves young batches alone (another process may be committing them) deletes nothing."""
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    proc = subprocess.Popen([sys.executable, "-c", KILLED, rt.settings.model_dump_json()], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    try:
        assert proc.stdout.readline().strip() == "put", proc.stderr.read()
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    assert proc.returncode == -signal.SIGKILL
    mine, shared = sha256_hex(b"only the killed batch"), sha256_hex(b"shared with a live batch")
    assert rt.blobs.exists(mine) and rt.blobs.exists(shared) and journalled(rt) == 2
    with rt.sessions() as db:
        live = blob_batch(rt.blobs, rt.journal, db).__enter__()
        live.put(b"shared with a live batch")
        assert rt.recover(min_age_s=600) == []  # too young to judge
        # an hour later for the dead batch (its rows dated back, not slept for): the live batch stays far
        # younger than the bound however slow the machine, so the recovery may judge the dead one alone
        t = rt.journal.table
        with rt.journal.engine.begin() as conn:
            conn.execute(update(t).where(t.c.batch != live.id).values(created_at=models.utcnow() - dt.timedelta(hours=1)))
        assert rt.recover(min_age_s=600) == [mine]  # the dead batch, not the live one
        assert not rt.blobs.exists(mine) and rt.blobs.exists(shared)
        live.rollback()  # the live batch fails too: now nobody needs it
    assert not rt.blobs.exists(shared) and journalled(rt) == 0


def test_journal_files_of_an_older_deployment_are_taken_in(tmp_path: Path, db_url: str) -> None:
    """``data/journals/*.journal`` (the flock journal before this one) are recovered after an upgrade."""
    runtime = Runtime(make_settings(db_url, tmp_path))
    try:
        key, _ = runtime.blobs.put(b"orphan of a killed upload")
        journals = runtime.settings.data_dir / "journals"
        journals.mkdir()
        (journals / "0123abcd.journal").write_text(key + "\n")
        assert runtime.recover() == [key]
        assert list(journals.glob("*.journal")) == [] and not runtime.blobs.exists(key)
    finally:
        runtime.close()


def test_a_put_after_the_batchs_first_write_keeps_the_invariant(rt: Runtime) -> None:
    """An import registers its phantom (a row) before its episodes' blobs: on SQLite the session then holds
    the write lock, and the journal row goes in the batch's transaction. Committed: referenced, nothing
    journalled; failed: the blob goes unless another batch journals it."""
    with rt.sessions() as db, blob_batch(rt.blobs, rt.journal, db) as batch:
        db.add(models.Model(name="first", version=1, algorithm="casog", checkpoint_blob="0" * 64,
                            config_blob="0" * 64, config={}, metrics={}))
        db.flush()  # the session writes first
        register(db, batch, "second", b"weights after a write", b"config after a write")
    assert rt.blobs.exists(sha256_hex(b"weights after a write")) and journalled(rt) == 0
    with rt.sessions() as other_db:
        other = blob_batch(rt.blobs, rt.journal, other_db).__enter__()
        other.put(b"shared after a write")
        other_db.rollback()
    with pytest.raises(RuntimeError), rt.sessions() as db, blob_batch(rt.blobs, rt.journal, db) as batch:
        db.add(models.Model(name="third", version=1, algorithm="casog", checkpoint_blob="0" * 64,
                            config_blob="0" * 64, config={}, metrics={}))
        db.flush()
        batch.put(b"only this batch, after a write")
        batch.put(b"shared after a write")
        raise RuntimeError("the import fails")
    assert not rt.blobs.exists(sha256_hex(b"only this batch, after a write"))
    assert rt.blobs.exists(sha256_hex(b"shared after a write"))  # the other batch still journals it
    other.rollback()
    assert not rt.blobs.exists(sha256_hex(b"shared after a write")) and journalled(rt) == 0
