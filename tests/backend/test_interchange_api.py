"""Datasets out in LeRobot and Minari (and our npz folder), with their annotations; sessions in from a
zipped LeRobot or Minari dataset — stored like an upload, all or nothing, sizes bounded, names that
would leave the folder refused; a clear 501 where the server lacks the ``interchange`` extra."""

from __future__ import annotations

import io
import json
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from casog.data.dataset import load_dataset
from casog.data.episode import episode_from_npz
from tests.backend.conftest import make_settings
from tests.backend.fakes import make_episode, upload

pytest.importorskip("pyarrow", reason="the interchange extra (pip install -e '.[interchange]')")
pytest.importorskip("minari", reason="the interchange extra (pip install -e '.[interchange]')")

FORMATS = ("lerobot", "minari")
MAX_UPLOAD = 8 << 20


@pytest.fixture
def settings(db_url: str, tmp_path: Path):
    return make_settings(db_url, tmp_path, max_upload_bytes=MAX_UPLOAD)


@pytest.fixture
def dataset(client) -> dict:
    ids = upload(client, [make_episode([0, 5, 5, 1, 3], operator="A", seed=1, name="a1"),
                          make_episode([0, 2, 4, 0], operator="A", seed=2, name="a2")],
                 operator={"anon_id": "A"}, date="2024-01-10")["episode_ids"]
    client.patch(f"/api/v1/episodes/{ids[0]}", json={"flags": ["odd"], "notes": "wobbly"})
    r = client.post(f"/api/v1/episodes/{ids[1]}/spans", json={"t_start": 1, "t_end": 2, "label": "tip-lost"})
    assert r.status_code == 201, r.text
    r = client.post("/api/v1/datasets", json={"name": "a", "filter": {"operator": "A"}})
    assert r.status_code == 201, r.text
    return {"id": r.json()["id"], "episode_ids": ids}


def _export(client, dataset_id: int, fmt: str, tmp: Path) -> Path:
    r = client.get(f"/api/v1/datasets/{dataset_id}/export.zip", params={"format": fmt})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/zip"
    expected = "a.zip" if fmt == "npz" else f"a-{fmt}.zip"  # the dataset's name, the format
    assert r.headers["content-disposition"].startswith(f'attachment; filename="{expected}"')
    zipfile.ZipFile(io.BytesIO(r.content)).extractall(tmp)
    return tmp


def test_npz_export_carries_the_annotations(client, dataset, tmp_path) -> None:
    root = _export(client, dataset["id"], "npz", tmp_path)
    assert len(load_dataset(root)) == 2  # still the folder `casog train --data` reads
    notes = json.loads((root / "annotations.json").read_text())
    by_id = {v["episode_id"]: v for v in notes.values()}
    a1, a2 = (by_id[i] for i in dataset["episode_ids"])
    assert (a1["flags"], a1["notes"], a1["spans"]) == (["odd"], "wobbly", [])
    assert [(s["t_start"], s["t_end"], s["label"]) for s in a2["spans"]] == [(1, 2, "tip-lost")]
    assert all((root / name).is_file() for name in notes)  # keyed by the exported file names


def _zip_folder(root: Path) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for p in sorted(root.rglob("*")):
            if p.is_file() and p.name != "annotations.json":
                zf.write(p, p.relative_to(root).as_posix())
    return buf.getvalue()


def _post_import(client, archive: bytes, fmt: str, **meta):
    return client.post("/api/v1/imports", data={"format": fmt, "metadata": json.dumps(meta)},
                       files={"archive": ("ds.zip", archive, "application/zip")})


@pytest.mark.parametrize("fmt", FORMATS)
def test_a_lab_dataset_comes_in_as_a_session(client, tmp_path, fmt) -> None:
    """Another lab's episodes, written in the format by the library, are stored as one session with the
    same arrays; the same archive again answers with the same session."""
    from casog.data.dataset import save_phantom
    from casog.data.episode import save_episode
    from casog.data.interchange import export_dataset
    from casog.sim.phantom import Phantom

    theirs = [make_episode([0, 0, 6, 0], operator="lab-B", seed=11), make_episode([1, 0, 0], operator="lab-B", seed=12)]
    folder = tmp_path / "theirs"
    save_phantom(Phantom.default(), folder)
    for i, ep in enumerate(theirs):
        save_episode(ep, folder / f"b{i}.npz")
    root = export_dataset(folder, tmp_path / fmt, fmt)
    archive = _zip_folder(tmp_path / fmt if fmt == "minari" else root)

    r = _post_import(client, archive, fmt, notes=f"from {fmt}")
    assert r.status_code == 201, r.text
    session = r.json()
    assert session["operator"]["anon_id"] == "lab-B" and session["notes"] == f"from {fmt}"
    assert session["uploaded_by"] == "no token (authentication off)"  # who imports is recorded (issue 32)
    for ep_id, ep in zip(session["episode_ids"], theirs, strict=True):
        got = client.get(f"/api/v1/episodes/{ep_id}").json()
        assert [s["action"] for s in got["steps"][:-1]] == ep.actions.tolist()
        assert [s["reward"] for s in got["steps"][:-1]] == pytest.approx(ep.rewards.tolist())
        assert [s["tip_x"] for s in got["steps"]] == pytest.approx(ep.tip[:, 0].tolist())
        raw = client.get(f"/api/v1/episodes/{ep_id}/arrays.npz")
        assert raw.status_code == 200, raw.text
        with np.load(io.BytesIO(raw.content)) as z:
            stored = episode_from_npz(z)
        assert np.array_equal(stored.wire, ep.wire)  # the masks bit for bit
    again = _post_import(client, archive, fmt, notes=f"from {fmt}")
    assert again.status_code == 200 and again.json()["id"] == session["id"]


@pytest.mark.parametrize("fmt", FORMATS)
def test_our_export_imported_back_is_recognised_as_the_same_episodes(client, dataset, tmp_path, fmt) -> None:
    root = _export(client, dataset["id"], fmt, tmp_path / "out")
    assert (root / "annotations.json").is_file()
    assert (root / "meta" / "info.json").is_file() if fmt == "lerobot" else list(root.rglob("main_data.hdf5"))
    r = _post_import(client, _zip_folder(root), fmt, notes="again")
    # lossless both ways: the episode files come back byte-identical, so they are already stored
    assert r.status_code == 409 and "already stored" in r.json()["error"]["message"], r.text


def _zip(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buf.getvalue()


def _import(client, archive: bytes, fmt: str = "lerobot"):
    return client.post("/api/v1/imports", data={"format": fmt},
                       files={"archive": ("ds.zip", archive, "application/zip")})


def test_import_refuses_bad_archives_and_stores_nothing(client) -> None:
    before = client.get("/api/v1/sessions").json()
    r = _import(client, b"not a zip")
    assert r.status_code == 422 and r.json()["error"]["field"] == "archive"
    r = _import(client, _zip({"../escape.json": b"{}"}))
    assert r.status_code == 422 and "leave" in r.json()["error"]["message"]
    r = _import(client, _zip({"meta/info.json": b"{}"}))  # not a LeRobot dataset: the member and its field named
    assert r.status_code == 422 and (r.json()["error"]["file"], r.json()["error"]["field"]) == \
        ("meta/info.json", "codebase_version")
    r = _import(client, _zip({"x.json": b"{}"}), fmt="rlds")
    assert r.status_code == 422 and r.json()["error"]["field"] == "format"
    r = client.post("/api/v1/imports", data={"format": "lerobot"})
    assert r.status_code == 422 and r.json()["error"]["field"] == "archive"
    assert client.get("/api/v1/sessions").json() == before


def test_import_bounds_the_unpacked_size_before_reading(client) -> None:
    limit = MAX_UPLOAD
    # one member that declares more than the upload limit (zeros deflate to almost nothing)
    big = _zip({"data/chunk-000/file-000.parquet": bytes(limit + 1)})
    assert len(big) < limit // 100
    r = _import(client, big)
    assert r.status_code == 413 and "unpacks to" in r.json()["error"]["message"]


def test_without_the_extra_both_directions_say_what_to_install(client, dataset, monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "pyarrow", None)  # what Python does when the package is absent
    r = client.get(f"/api/v1/datasets/{dataset['id']}/export.zip", params={"format": "lerobot"})
    assert r.status_code == 501 and "interchange" in r.json()["error"]["message"], r.text
    r = _import(client, _zip({"meta/info.json": b"{}"}))
    assert r.status_code == 501 and "pip install" in r.json()["error"]["message"]
    r = client.get(f"/api/v1/datasets/{dataset['id']}/export.zip", params={"format": "npz"})
    assert r.status_code == 200  # our own format needs nothing extra
    r = client.get(f"/api/v1/datasets/{dataset['id']}/export.zip", params={"format": "rlds"})
    assert r.status_code == 422


def test_masks_survive_the_round_trip_bit_for_bit(client, dataset, tmp_path) -> None:
    root = _export(client, dataset["id"], "npz", tmp_path / "npz")
    ours = load_dataset(root)
    from casog.data.interchange import import_dataset

    lr = _export(client, dataset["id"], "lerobot", tmp_path / "lr")
    back = import_dataset(lr, tmp_path / "back", "lerobot")
    for a, b in zip(sorted(ours.episodes, key=lambda e: e.length), sorted(back.episodes, key=lambda e: e.length),
                    strict=True):
        assert np.array_equal(a.wire, b.wire) and np.array_equal(a.actions, b.actions)


def test_a_jobs_tensorboard_files_download_as_a_zip(client, runtime, dataset) -> None:
    job = client.post("/api/v1/jobs", json={"algorithm": "bc", "dataset_id": dataset["id"], "preset": "smoke"})
    assert job.status_code == 202, job.text
    job_id = job.json()["id"]
    r = client.get(f"/api/v1/jobs/{job_id}/tensorboard.zip")
    assert r.status_code == 404 and "no TensorBoard event files" in r.json()["error"]["message"]
    assert client.get("/api/v1/jobs/999999/tensorboard.zip").status_code == 404
    # the layout the worker gives a run (work/job-N/run) and the trainer its event files (run/tensorboard)
    events = runtime.settings.resolved_work_dir / f"job-{job_id}" / "run" / "tensorboard"
    events.mkdir(parents=True)
    (events / "events.out.tfevents.1.host").write_bytes(b"\x00event")
    r = client.get(f"/api/v1/jobs/{job_id}/tensorboard.zip")
    assert r.status_code == 200 and f"job-{job_id}-tensorboard.zip" in r.headers["content-disposition"]
    with zipfile.ZipFile(io.BytesIO(r.content)) as zf:
        assert zf.namelist() == [f"job-{job_id}/events.out.tfevents.1.host"]
        assert zf.read(zf.namelist()[0]) == b"\x00event"


@pytest.mark.parametrize("fmt", FORMATS)
def test_casog_export_of_a_platform_dataset_by_id(client, dataset, tmp_path, fmt) -> None:
    """``casog export --url URL ID OUT``: the service's export unpacked into OUT, readable by the library."""
    from casog.commands.interchange import download_export
    from casog.data.interchange import read_dataset

    out = download_export(client, dataset["id"], fmt, tmp_path / "out")  # TestClient is an httpx.Client
    assert (out / "annotations.json").is_file()
    back = read_dataset(out, fmt)
    assert sorted(e.length for e in back.episodes) == [4, 5]
    with pytest.raises(FileExistsError):
        download_export(client, dataset["id"], fmt, out)  # never into a folder that holds something
    with pytest.raises(ValueError, match="404"):
        download_export(client, 999_999, fmt, tmp_path / "none")
    assert not (tmp_path / "none").exists()  # a refused download leaves nothing
