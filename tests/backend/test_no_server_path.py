"""No error body shows where the server keeps its files: what a library or the OS puts in an exception's
text (h5py, pyarrow and numpy name the file they failed on) reaches the client without the data folder,
the system's temporary folder (uploads spool there) or the working directory — on imports and uploads,
the two doors that hand the server's files to libraries."""

from __future__ import annotations

import io
import json
import os
import tempfile
import zipfile
from pathlib import Path

import pytest

from backend.errors import SERVER_PATH, scrub_paths, server_roots
from tests.backend.fakes import make_episode, npz_bytes


def zipped(files: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for name, data in files.items():
            zf.writestr(name, data)
    return buf.getvalue()


def leaks(body: dict, settings) -> list[str]:
    shown = json.dumps(body)
    paths = {str(settings.data_dir), str(settings.data_dir.resolve()), tempfile.gettempdir(), os.getcwd()}
    return sorted(p for p in paths if p in shown)


def test_scrub_paths_keeps_everything_else() -> None:
    roots = ("/srv/casog", "/tmp")
    body = {"error": {"message": "Unable to open file (name = '/srv/casog/tmp/import-1/data/main_data.hdf5', "
                                 "errno = 2); see /api/v1/imports; data/metadata.json; /tmpfoo", "field": "archive"},
            "details": [{"input": "/tmp/x y"}]}
    assert scrub_paths(body, roots) == {
        "error": {"message": f"Unable to open file (name = '{SERVER_PATH}', errno = 2); see /api/v1/imports; "
                             "data/metadata.json; /tmpfoo", "field": "archive"},
        "details": [{"input": f"{SERVER_PATH} y"}]}
    assert "/" not in server_roots(Path("/"))  # a data folder at / would otherwise scrub every path


@pytest.mark.parametrize("fmt", ["lerobot", "minari"])
def test_an_import_error_naming_server_files_shows_none(client, settings, monkeypatch, fmt) -> None:
    pytest.importorskip("pyarrow")
    pytest.importorskip("minari")
    from casog.data import interchange as library

    def failing(src, *a, **k):  # outside the import's own folder, which its own refusal names relative
        raise OSError(f"Unable to open file (name = '{settings.data_dir.resolve() / 'blobs' / 'ab' / 'cd'}', "
                      f"errno = 2) beside {tempfile.gettempdir()}/spool-1234 in {os.getcwd()}")

    monkeypatch.setattr(library, "read_dataset", failing)
    r = client.post("/api/v1/imports", data={"format": fmt},
                    files=[("archive", ("a.zip", zipped({"meta/info.json": b"{}"}), "application/zip"))])
    assert r.status_code == 422, r.text
    assert leaks(r.json(), settings) == [], r.text
    assert SERVER_PATH in r.json()["error"]["message"] and r.json()["error"]["field"] == "archive"


def test_an_upload_error_naming_server_files_shows_none(client, settings, monkeypatch) -> None:
    from backend.services import uploads

    def failing(z, name):
        raise OSError(f"[Errno 5] Input/output error: '{settings.data_dir / 'tmp' / 'upload-1' / 'file-0'}' "
                      f"(spooled from {tempfile.gettempdir()}/tmpabc)")

    monkeypatch.setattr(uploads, "episode_from_npz", failing)
    r = client.post("/api/v1/sessions", data={"metadata": "{}"},
                    files=[("files", ("a.npz", npz_bytes(make_episode([0, 1, 0])), "application/octet-stream"))])
    assert r.status_code == 422, r.text
    assert leaks(r.json(), settings) == [], r.text
    assert r.json()["error"]["file"] == "a.npz" and SERVER_PATH in r.json()["error"]["message"]
