"""POST /imports with a mapping: a LeRobot or Minari dataset that casog did not write comes in as one
session (SQLite and PostgreSQL); one that cannot fit is a 4xx that says which mapping key to set."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from tests.backend.conftest import make_settings
from tests.outside_data import png, rollouts, write_lerobot_v3

pytest.importorskip("pyarrow", reason="the interchange extra (pip install -e '.[interchange]')")

MAPPING = {"phantom": "default", "wire": {"key": "observation.images.wire", "channel": 0},
           "tip": {"key": "observation.state", "index": [0, 1]}, "operator_id": "lab-c"}


@pytest.fixture
def settings(db_url: str, tmp_path: Path):
    return make_settings(db_url, tmp_path, max_upload_bytes=8 << 20)


@pytest.fixture(scope="module")
def truth():
    return rollouts(2, seed=3)


def _zip(root: Path) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for p in sorted(root.rglob("*")):
            if p.is_file():
                zf.write(p, p.relative_to(root).as_posix())
    return buf.getvalue()


def _post(client, archive: bytes, mapping: dict | str | None, fmt: str = "lerobot"):
    data = {"format": fmt}
    if mapping is not None:
        data["mapping"] = mapping if isinstance(mapping, str) else json.dumps(mapping)
    return client.post("/api/v1/imports", data=data, files={"archive": ("lab.zip", archive, "application/zip")})


@pytest.fixture
def archive(truth, tmp_path) -> bytes:
    for ep in truth:
        ep["rgb"] = np.zeros((len(ep["obs"]), 140, 140, 3), np.uint8)
    return _zip(write_lerobot_v3(tmp_path / "lab", truth))


def test_an_outside_lerobot_dataset_comes_in_with_a_mapping(client, archive, truth) -> None:
    r = _post(client, archive, MAPPING)
    assert r.status_code == 201, r.text
    session = r.json()
    assert session["operator"]["anon_id"] == "lab-c" and session["phantom_id"] == "default"
    for ep_id, want in zip(session["episode_ids"], truth, strict=True):
        got = client.get(f"/api/v1/episodes/{ep_id}").json()
        t = len(want["actions"]) - 1  # the last LeRobot row is o_T
        assert [s["action"] for s in got["steps"][:-1]] == want["actions"][:t].tolist()
        assert [s["reward"] for s in got["steps"][:-1]] == pytest.approx(want["rewards"][:t].tolist())
    again = _post(client, archive, MAPPING)
    assert again.status_code == 200 and again.json()["id"] == session["id"]


def test_without_a_mapping_or_with_a_wrong_one_the_answer_says_what_to_set(client, archive) -> None:
    r = _post(client, archive, None)
    assert r.status_code == 422 and "needs a mapping" in r.json()["error"]["message"], r.text
    assert r.json()["error"]["field"] == "mapping"
    r = _post(client, archive, {"phantom": "default"})
    assert r.status_code == 422 and r.json()["error"]["field"] == "mapping.wire", r.text
    assert "name the guidewire mask" in r.json()["error"]["message"]
    assert "observation.images.wire" in r.json()["error"]["message"]  # what the dataset has
    r = _post(client, archive, {**MAPPING, "phantom": "nowhere"})
    assert r.status_code == 422 and "register it first" in r.json()["error"]["message"], r.text
    r = _post(client, archive, {**MAPPING, "colour": "red"})
    assert r.status_code == 422 and r.json()["error"]["field"] == "mapping.colour", r.text
    r = _post(client, archive, "{not json")
    assert r.status_code == 422 and "not JSON" in r.json()["error"]["message"]
    r = _post(client, archive, json.dumps({**MAPPING, "operator_id": "x" * 70_000}))
    assert r.status_code == 413 and r.json()["error"]["field"] == "mapping"
    assert all(s["operator"]["anon_id"] != "lab-c" for s in client.get("/api/v1/sessions").json())  # nothing stored


def test_a_phantom_from_a_mask_image_in_the_archive_is_registered(client, truth, tmp_path) -> None:
    from casog.sim.phantom import Phantom

    for ep in truth:
        ep["rgb"] = np.zeros((len(ep["obs"]), 140, 140, 3), np.uint8)
    folder = write_lerobot_v3(tmp_path / "lab", truth)
    d = Phantom.default()
    (folder / "vessel.png").write_bytes(png(d.vessel_mask.astype(np.uint8) * 255))
    mapping = {**MAPPING, "phantom": {"mask": "vessel.png", "id": "lab-c-phantom", "outset": [d.outset[0], d.outset[1] - 2],
                                      "target": list(d.target)}}
    assert client.get("/api/v1/phantoms/lab-c-phantom").status_code == 404
    r = _post(client, _zip(folder), mapping)
    assert r.status_code == 201, r.text
    assert r.json()["phantom_id"] == "lab-c-phantom"
    assert client.get("/api/v1/phantoms/lab-c-phantom").status_code == 200
