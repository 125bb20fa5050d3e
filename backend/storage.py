"""One storage interface for everything the service keeps as files: blobs, job folders (the dataset a job
trains on, its run folder with checkpoints, TensorBoard event files and logs), the viewer's key.

Two implementations behind :class:`Storage`:

* :class:`LocalStorage` — a folder (``file://`` URL, the embedded default: the data folder, laid out
  exactly as before this interface existed, so existing data keeps working);
* :class:`ObjectStorage` — an object store through ``obstore`` (``s3://bucket/prefix``, ``gs://…``,
  ``az://…``; the credentials and endpoint come from the usual variables: ``AWS_ACCESS_KEY_ID``,
  ``AWS_SECRET_ACCESS_KEY``, ``AWS_REGION``, ``AWS_ENDPOINT_URL``, ``AWS_ALLOW_HTTP`` …).

Keys are ``/``-separated relative paths (``blobs/ab/cdef…``, ``jobs/job-3/run/model.safetensors``); no part
may be empty, ``..`` or start with a dot (hidden names are the local disk's temporary files). A missing key
raises :class:`FileNotFoundError` on both. Every put is atomic: a reader sees the old object or the new one,
never part of one (a single PUT on an object store; a temporary file renamed on the disk).
"""

from __future__ import annotations

import io
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO, Protocol
from urllib.parse import unquote, urlparse

from casog.files import atomic_write_bytes

Seen = dict[str, tuple[int, int]]
"""What :meth:`Storage.upload_dir` uploaded from a folder: relative path → (mtime_ns, size)."""


def check_key(key: str) -> str:
    parts = key.split("/")
    if not key or "\\" in key or any(not p or p == ".." or p.startswith(".") for p in parts):
        raise ValueError(f"not a storage key: {key!r}")
    return key


def join(*parts: str) -> str:
    """``join("jobs", "job-3/run")`` → ``jobs/job-3/run`` (empty parts dropped)."""
    return "/".join(p.strip("/") for p in parts if p.strip("/"))


class Storage(Protocol):
    """What the service needs of a place to keep bytes by key."""

    url: str
    """Where it is (``file:///srv/casog/data``, ``s3://bucket/prefix``); a :meth:`sub` store's names its prefix."""

    def put(self, key: str, data: bytes) -> None:
        """Store ``data`` under ``key``, replacing what was there, atomically."""

    def put_if_absent(self, key: str, data: bytes) -> bool:
        """Store ``data`` only if nothing is under ``key`` (decided by the store, not by a look first);
        true if this call created it."""

    def get(self, key: str) -> bytes: ...

    def open(self, key: str) -> BinaryIO: ...

    def exists(self, key: str) -> bool: ...

    def delete(self, key: str) -> None:
        """Remove ``key``; a missing key is no error."""

    def list(self, prefix: str = "") -> Iterator[str]:
        """The keys that start with ``prefix`` (a plain string prefix, as S3 has it), sorted."""

    def sub(self, prefix: str) -> Storage:
        """The same store seen from under ``prefix``: its keys are relative to it."""

    def local_path(self, key: str) -> Path | None:
        """The file a key is kept in when the store is a local folder (work there in place); else None."""

    def upload_dir(self, folder: Path, prefix: str, seen: Seen | None = None, skip: tuple[str, ...] = ()) -> list[str]:
        """Put every file under ``folder`` (hidden names, and the top-level names in ``skip``, left out) at
        ``prefix/<relative path>``; with ``seen``, only those changed since it was last filled in (and fill
        it in). Returns the keys put."""

    def download_prefix(self, prefix: str, folder: Path) -> list[Path]:
        """Write every key under ``prefix/`` to ``folder/<rest of the key>`` (atomically); returns the files."""


class _Folders:
    """upload_dir / download_prefix, written once on top of the methods above."""

    def upload_dir(self, folder: Path, prefix: str, seen: Seen | None = None, skip: tuple[str, ...] = ()) -> list[str]:
        folder = Path(folder)
        local = self.local_path(prefix) if prefix else None
        if local is not None and local.resolve() == folder.resolve():
            return []  # already there: the job folder of a local store is worked in in place
        put = []
        for path in sorted(folder.rglob("*")):
            rel = path.relative_to(folder).as_posix()
            parts = rel.split("/")
            if not path.is_file() or parts[0] in skip or any(p.startswith(".") for p in parts):
                continue
            st = path.stat()
            stamp = (st.st_mtime_ns, st.st_size)
            if seen is not None and seen.get(rel) == stamp:
                continue
            key = join(prefix, rel)
            self.put(key, path.read_bytes())
            put.append(key)
            if seen is not None:
                seen[rel] = stamp
        return put

    def download_prefix(self, prefix: str, folder: Path) -> list[Path]:
        folder = Path(folder)
        base = join(prefix)
        local = self.local_path(base) if base else None
        if local is not None and local.resolve() == folder.resolve():
            return sorted(p for p in folder.rglob("*") if p.is_file() and not p.name.startswith("."))
        out = []
        for key in self.list(base + "/" if base else ""):
            target = folder / key[len(base):].lstrip("/")
            target.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(target, self.get(key), mode=0o600)
            out.append(target)
        return out


class LocalStorage(_Folders):
    """Keys as files under ``root`` (``root/blobs/ab/cdef…``), written to a hidden temporary file, fsynced
    and renamed; owner-only (0600)."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        self.url = self.root.resolve().as_uri()

    def _path(self, key: str) -> Path:
        return self.root / check_key(key)

    def put(self, key: str, data: bytes) -> None:
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(path, data, fsync=True, mode=0o600)

    def put_if_absent(self, key: str, data: bytes) -> bool:
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name[:100]}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.chmod(tmp, 0o600)
            try:
                os.link(tmp, path)  # fails if the name exists: the file system decides, not a look first
            except FileExistsError:
                return False
            return True
        finally:
            os.unlink(tmp)

    def get(self, key: str) -> bytes:
        return self._path(key).read_bytes()

    def open(self, key: str) -> BinaryIO:
        return self._path(key).open("rb")

    def exists(self, key: str) -> bool:
        return self._path(key).is_file()

    def delete(self, key: str) -> None:
        self._path(key).unlink(missing_ok=True)

    def list(self, prefix: str = "") -> Iterator[str]:
        # Walk only the folder the prefix names (``blobs/ab`` walks blobs/, keeping names from ab on).
        head, _, _ = prefix.rpartition("/")
        start = self.root / head if head else self.root
        if not start.is_dir():
            return
        for dirpath, dirnames, filenames in os.walk(start):
            dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
            rel_dir = Path(dirpath).relative_to(self.root).as_posix()
            for name in sorted(filenames):
                if name.startswith("."):
                    continue
                key = name if rel_dir == "." else f"{rel_dir}/{name}"
                if key.startswith(prefix):
                    yield key

    def sub(self, prefix: str) -> LocalStorage:
        return LocalStorage(self.root / check_key(join(prefix)))

    def local_path(self, key: str) -> Path | None:
        return self._path(key)


class ObjectStorage(_Folders):
    """Keys as objects under ``prefix`` in an obstore store (S3, GCS, Azure, or obstore's own local one)."""

    def __init__(self, store, url: str, prefix: str = ""):
        self.store = store
        self.url = url
        self.prefix = join(prefix)

    def _k(self, key: str) -> str:
        return join(self.prefix, check_key(key))

    def put(self, key: str, data: bytes) -> None:
        import obstore

        obstore.put(self.store, self._k(key), data)

    def put_if_absent(self, key: str, data: bytes) -> bool:
        import obstore
        from obstore.exceptions import AlreadyExistsError

        try:
            # If-None-Match: * on S3; one PUT (a conditional multipart upload is not on every store)
            obstore.put(self.store, self._k(key), data, mode="create", use_multipart=False)
        except AlreadyExistsError:
            return False
        return True

    def get(self, key: str) -> bytes:
        import obstore

        return bytes(obstore.get(self.store, self._k(key)).bytes())  # FileNotFoundError when missing

    def open(self, key: str) -> BinaryIO:
        # Whole objects: every one the service reads is bounded (an episode, a mask, a checkpoint).
        return io.BytesIO(self.get(key))

    def exists(self, key: str) -> bool:
        import obstore

        try:
            obstore.head(self.store, self._k(key))
        except FileNotFoundError:
            return False
        return True

    def delete(self, key: str) -> None:
        import obstore

        try:
            obstore.delete(self.store, self._k(key))
        except FileNotFoundError:
            pass

    def list(self, prefix: str = "") -> Iterator[str]:
        import obstore

        # obstore lists by path segments; the string prefix's last part is filtered here.
        head, _, _ = prefix.rpartition("/")
        base = join(self.prefix, head)
        cut = len(self.prefix) + 1 if self.prefix else 0
        keys = []
        for batch in obstore.list(self.store, prefix=base or None):
            for meta in batch:
                key = meta["path"][cut:]
                if key.startswith(prefix):
                    keys.append(key)
        yield from sorted(keys)

    def sub(self, prefix: str) -> ObjectStorage:
        return ObjectStorage(self.store, self.url.rstrip("/") + "/" + check_key(join(prefix)),
                             join(self.prefix, prefix))

    def local_path(self, key: str) -> Path | None:
        return None


def open_storage(url: str) -> LocalStorage | ObjectStorage:
    """The store a ``CASOG_STORAGE_URL`` names: ``file:///path`` (a folder) or an obstore URL (``s3://…``:
    credentials, region and endpoint from the environment as the AWS tools read them)."""
    parsed = urlparse(url)
    if parsed.scheme in ("", "file"):
        return LocalStorage(unquote(parsed.path) if parsed.scheme else url)
    if parsed.scheme not in ("s3", "s3a", "gs", "az", "abfs", "abfss", "memory"):
        raise ValueError(f"CASOG_STORAGE_URL: unsupported scheme {parsed.scheme!r} (file, s3, gs, az)")
    from obstore.store import from_url

    options: dict = {}
    if parsed.scheme in ("s3", "s3a"):
        if endpoint := os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL"):
            options["endpoint"] = endpoint
        if os.environ.get("AWS_ALLOW_HTTP", "").lower() in ("1", "true", "yes"):
            options["client_options"] = {"allow_http": True}
    return ObjectStorage(from_url(url, **options), url.rstrip("/"))
