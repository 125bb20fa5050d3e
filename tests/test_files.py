"""casog.files: a write replaces the file whole, and a write that raises leaves the old one and no temp file."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from casog.files import atomic_open, atomic_path, atomic_write_bytes, atomic_write_text


class Boom(Exception):
    pass


def test_a_write_replaces_the_file_and_leaves_nothing_beside_it(tmp_path: Path) -> None:
    path = tmp_path / "state.json"
    atomic_write_text(path, "old")
    atomic_write_bytes(path, b"new", fsync=True)
    assert path.read_bytes() == b"new"
    assert [p.name for p in tmp_path.iterdir()] == ["state.json"]


def test_a_write_that_raises_keeps_the_old_file_and_removes_its_temp_file(tmp_path: Path) -> None:
    path = tmp_path / "episode.npz"
    path.write_bytes(b"old")
    with pytest.raises(Boom), atomic_open(path, fsync=True) as f:
        f.write(b"half of the new")
        raise Boom
    seen: list[Path] = []
    with pytest.raises(Boom), atomic_path(path) as tmp:
        seen.append(tmp)
        tmp.write_bytes(b"half of the new")
        raise Boom
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["episode.npz"]
    assert seen[0].parent == tmp_path  # same folder: os.replace never crosses a file system


def test_the_temp_path_is_hidden_and_ends_in_the_suffix_a_writer_needs(tmp_path: Path) -> None:
    path = tmp_path / "mask.png"
    with atomic_path(path, suffix=".png") as tmp:
        assert tmp.name.startswith(".mask.png.") and tmp.suffix == ".png" and tmp.exists()
        tmp.write_bytes(b"png")
    assert path.read_bytes() == b"png" and not tmp.exists()


def test_mode_sets_the_permission_bits(tmp_path: Path) -> None:
    path = tmp_path / "signin.token"
    atomic_write_text(path, "secret\n", mode=0o600)
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    umask = os.umask(0)
    os.umask(umask)
    atomic_write_text(path, "public\n")  # the default: as open() makes a file
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o666 & ~umask
