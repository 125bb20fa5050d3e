"""Files written atomically: a temporary file in the same folder, then ``os.replace`` over the target.

A reader, or a process killed mid-write, sees the old file or the new one, never half of one; a write
that raises removes its temporary file and leaves the old file as it was. The temporary name is hidden
(``.<name>.<random><suffix>``) and ends in ``.tmp`` unless told otherwise, so globs such as ``*.npz``
never pick it up. ``mode`` is the new file's permission bits before the umask, as for ``open``
(``0o600``: owner only).
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO


def _reserve(path: Path, suffix: str, mode: int) -> Path:
    """Create a new, empty temporary file beside ``path`` (``O_EXCL``: never one another writer holds)."""
    while True:  # the name cut short: a long one plus the random part may pass the file system's limit
        tmp = path.with_name(f".{path.name[:100]}.{secrets.token_hex(4)}{suffix}")
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode))
        except FileExistsError:
            continue
        return tmp


@contextmanager
def atomic_path(path: str | os.PathLike, *, suffix: str = ".tmp", mode: int = 0o666) -> Iterator[Path]:
    """A temporary path beside ``path`` for writers that want a file name (safetensors' ``save_file``,
    ``cv2.imwrite``); renamed over ``path`` when the block ends, removed when it raises.

    ``suffix`` ends the temporary name: ``cv2.imwrite`` picks the image format from it.
    """
    path = Path(path)
    tmp = _reserve(path, suffix, mode)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextmanager
def atomic_open(path: str | os.PathLike, *, fsync: bool = False, mode: int = 0o666) -> Iterator[BinaryIO]:
    """A binary file open for writing that becomes ``path`` when the block ends (closed first).

    ``fsync``: flush the data to disk before the rename, for files a power loss must not empty.
    """
    with atomic_path(path, mode=mode) as tmp, open(tmp, "wb") as f:
        yield f
        if fsync:
            f.flush()
            os.fsync(f.fileno())


def atomic_write_bytes(path: str | os.PathLike, data: bytes, *, fsync: bool = False, mode: int = 0o666) -> None:
    """Replace ``path`` by ``data`` atomically."""
    with atomic_open(path, fsync=fsync, mode=mode) as f:
        f.write(data)


def atomic_write_text(path: str | os.PathLike, text: str, *, fsync: bool = False, mode: int = 0o666) -> None:
    """Replace ``path`` by ``text`` (UTF-8) atomically."""
    atomic_write_bytes(path, text.encode(), fsync=fsync, mode=mode)
