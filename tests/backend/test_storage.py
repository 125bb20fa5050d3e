"""The storage interface's contract (``backend/storage.py``), the same tests on both implementations: a local
folder and an object store (moto's S3 server on 127.0.0.1, a fresh bucket each)."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from backend.storage import LocalStorage, ObjectStorage, Storage, check_key, open_storage


@pytest.fixture
def store(storage_url: str) -> Storage:
    return open_storage(storage_url)


def test_open_storage_picks_the_implementation(storage_kind: str, store: Storage) -> None:
    assert isinstance(store, LocalStorage if storage_kind == "local" else ObjectStorage)
    assert (store.local_path("a/b") is not None) == (storage_kind == "local")


def test_put_get_open_exists_delete(store: Storage) -> None:
    assert not store.exists("jobs/job-1/run.json")
    store.put("jobs/job-1/run.json", b"{}")
    assert store.exists("jobs/job-1/run.json") and store.get("jobs/job-1/run.json") == b"{}"
    with store.open("jobs/job-1/run.json") as f:
        assert f.read() == b"{}"
    store.put("jobs/job-1/run.json", b'{"a": 1}')  # replaced whole
    assert store.get("jobs/job-1/run.json") == b'{"a": 1}'
    store.delete("jobs/job-1/run.json")
    assert not store.exists("jobs/job-1/run.json")
    store.delete("jobs/job-1/run.json")  # a missing key is no error to delete


def test_missing_key_raises_file_not_found(store: Storage) -> None:
    with pytest.raises(FileNotFoundError):
        store.get("nothing/here")
    with pytest.raises(FileNotFoundError):
        store.open("nothing/here")


@pytest.mark.parametrize("key", ["", "/abs", "a//b", "a/../b", "a/.hidden", "a\\b", ".tmp"])
def test_keys_are_checked(store: Storage, key: str) -> None:
    with pytest.raises(ValueError):
        store.put(key, b"x")
    with pytest.raises(ValueError):
        check_key(key)


def test_list_by_string_prefix_sorted(store: Storage) -> None:
    for key in ["blobs/ab/1", "blobs/ac/2", "blobs/ab/0", "jobs/job-1/a", "jobs/job-10/b", "top"]:
        store.put(key, key.encode())
    assert list(store.list("blobs/ab")) == ["blobs/ab/0", "blobs/ab/1"]
    assert list(store.list("blobs/")) == ["blobs/ab/0", "blobs/ab/1", "blobs/ac/2"]
    assert list(store.list("jobs/job-1")) == ["jobs/job-1/a", "jobs/job-10/b"]  # a string prefix, as S3's
    assert list(store.list("jobs/job-1/")) == ["jobs/job-1/a"]
    assert list(store.list("nope/")) == []
    assert len(list(store.list(""))) == 6
    sub = store.sub("blobs")
    assert list(sub.list("ab/")) == ["ab/0", "ab/1"] and sub.get("ac/2") == b"blobs/ac/2"
    sub.put("ad/3", b"3")
    assert store.get("blobs/ad/3") == b"3"


def test_put_if_absent_is_decided_by_the_store(store: Storage) -> None:
    assert store.put_if_absent("viewer.key", b"first")
    assert not store.put_if_absent("viewer.key", b"second")
    assert store.get("viewer.key") == b"first"
    # many at once: exactly one wins, and what is stored is the winner's
    won: list[bytes] = []
    start = threading.Barrier(6)

    def one(i: int) -> None:
        start.wait()
        if store.put_if_absent("race", f"writer {i}".encode()):
            won.append(f"writer {i}".encode())

    threads = [threading.Thread(target=one, args=(i,)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(won) == 1 and store.get("race") == won[0]


def test_no_partial_object_is_ever_visible(store: Storage) -> None:
    """A reader during a put of a large object sees the old bytes or the new ones, never a mix or a prefix."""
    old, new = b"o" * 3_000_000, b"n" * 6_000_000  # the new one over obstore's multipart threshold (5 MiB)
    store.put("big", old)
    seen: set[int] = set()
    done = threading.Event()

    def read() -> None:
        while not done.is_set():
            data = store.get("big")
            assert data in (old, new), (len(data), data[:1], data[-1:])
            seen.add(len(data))

    reader = threading.Thread(target=read)
    reader.start()
    try:
        for _ in range(3):
            store.put("big", new)
            store.put("big", old)
    finally:
        done.set()
        reader.join()
    assert seen <= {len(old), len(new)}
    assert [k for k in store.list("") if k != "big"] == []  # no temporary left behind


def test_upload_dir_and_download_prefix(store: Storage, tmp_path: Path) -> None:
    run = tmp_path / "run"
    (run / "checkpoint").mkdir(parents=True)
    (run / "model.safetensors").write_bytes(b"weights")
    (run / "checkpoint" / "state.json").write_text('{"step": 5}')
    (run / ".model.safetensors.1234.tmp").write_bytes(b"half")  # a writer's temporary: never uploaded
    seen: dict = {}
    assert store.upload_dir(run, "jobs/job-2/run", seen) == ["jobs/job-2/run/checkpoint/state.json",
                                                             "jobs/job-2/run/model.safetensors"]
    assert store.upload_dir(run, "jobs/job-2/run", seen) == []  # nothing changed
    (run / "checkpoint" / "state.json").write_text('{"step": 10}')
    assert store.upload_dir(run, "jobs/job-2/run", seen) == ["jobs/job-2/run/checkpoint/state.json"]
    back = tmp_path / "elsewhere"
    got = store.download_prefix("jobs/job-2/run", back)
    assert sorted(p.relative_to(back).as_posix() for p in got) == ["checkpoint/state.json", "model.safetensors"]
    assert (back / "checkpoint" / "state.json").read_text() == '{"step": 10}'
    assert store.download_prefix("jobs/job-3", tmp_path / "none") == []


def test_a_local_store_works_in_place(tmp_path: Path) -> None:
    """The local store's job folder is the folder itself: upload and download are no copies."""
    store = LocalStorage(tmp_path / "data")
    folder = store.local_path("jobs/job-1")
    folder.mkdir(parents=True)
    (folder / "a").write_bytes(b"1")
    assert store.upload_dir(folder, "jobs/job-1") == []
    assert store.download_prefix("jobs/job-1", folder) == [folder / "a"]
    assert store.get("jobs/job-1/a") == b"1"


def test_the_default_is_the_data_folder_laid_out_as_before(tmp_path: Path) -> None:
    """``file://`` over the data folder: blobs at ``data/blobs/ab/cdef…``, jobs at ``data/jobs/job-N``."""
    from backend.blobs import sha256_hex
    from backend.runtime import Runtime
    from backend.settings import Settings

    rt = Runtime(Settings(data_dir=tmp_path / "data", database_url=f"sqlite:///{tmp_path / 'c.db'}", _env_file=None))
    try:
        key, created = rt.blobs.put(b"mask")
        assert created and key == sha256_hex(b"mask")
        assert (tmp_path / "data" / "blobs" / key[:2] / key[2:]).read_bytes() == b"mask"
        assert rt.job_folder("job-4") == tmp_path / "data" / "jobs" / "job-4"
        assert list(rt.blobs.keys()) == [key]
    finally:
        rt.close()


def test_storage_settings(tmp_path: Path) -> None:
    from pydantic import ValidationError

    from backend.settings import Settings

    s = Settings(data_dir=tmp_path / "data", _env_file=None)
    assert s.resolved_storage_url == (tmp_path / "data").resolve().as_uri() and s.is_local_storage
    with pytest.raises(ValidationError, match="CASOG_BLOB_DIR and CASOG_WORK_DIR"):
        Settings(storage_url="s3://bucket/prefix", blob_dir=tmp_path / "b", _env_file=None)
    with pytest.raises(ValueError, match="unsupported scheme 'ftp'"):
        open_storage("ftp://host/x")
