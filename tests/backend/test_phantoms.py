"""Phantoms as first-class records (issue 29 D): degenerate geometry refused, registering from a mask image.

Every test with ``client`` runs on SQLite and on PostgreSQL (``engine_kind`` in conftest).
"""

from __future__ import annotations

import base64

import cv2
import numpy as np
import pytest

from backend import models
from casog.sim.phantom import Phantom

PHANTOMS = "/api/v1/phantoms"


def _definition(**changes) -> dict:
    d = Phantom.default().to_json()
    d.update({"id": "p2", **changes})
    return d


def _stored_ids(client) -> list[str]:
    return [p["id"] for p in client.get(PHANTOMS).json()]


# ----------------------------------------------------------------------------- degenerate geometry: 422
@pytest.mark.parametrize(("changes", "says"), [
    # the correct path is one node: a delivery there made POST /teleop/step answer 500 before
    ({"target_node": Phantom.default().outset_node}, "correct path is 0.0 px"),
    ({"nodes": [[70.0, 139.0]], "edges": [], "radius": [2.0], "outset_node": 0, "target_node": 0},
     "at least two centerline nodes"),
    # two nodes 1 px apart: connected, but far shorter than a delivery needs
    ({"nodes": [[70.0, 130.0], [70.0, 129.0]], "edges": [[0, 1]], "radius": [2.0, 2.0], "outset_node": 0,
      "target_node": 1}, "correct path is 1.0 px"),
])
def test_degenerate_phantom_is_422_and_nothing_is_stored(client, runtime, changes: dict, says: str) -> None:
    r = client.post(PHANTOMS, json={"definition": _definition(**changes)})
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["field"] == "definition" and "degenerate" in err["message"] and says in err["message"], err
    assert client.get(f"{PHANTOMS}/p2").status_code == 404
    assert _stored_ids(client) == ["default"]
    with runtime.sessions() as db:
        assert db.query(models.Phantom).count() == 1


def test_unconnected_target_is_422(client) -> None:
    d = _definition()
    d["nodes"] = [*d["nodes"], [5.0, 5.0]]  # an island: a node with no edge, outside every vessel
    d["radius"] = [*d["radius"], 2.0]
    d["target_node"] = len(d["nodes"]) - 1
    r = client.post(PHANTOMS, json={"definition": d})
    assert r.status_code == 422, r.text
    assert r.json()["error"]["field"] == "definition"
    assert _stored_ids(client) == ["default"]


def test_sound_phantom_registers_and_teleop_runs_on_it(client) -> None:
    ph = Phantom.generate(3)
    r = client.post(PHANTOMS, json={"definition": ph.to_json()})
    assert r.status_code == 201, r.text
    assert r.json()["id"] == "generated-3"
    r = client.post("/api/v1/teleop/step", json={"phantom_id": "generated-3", "seed": 1, "actions": [0, 0]})
    assert r.status_code == 200, r.text
    assert r.json()["step"] == 2


# ----------------------------------------------------------------------------- from a mask image
def _png_bytes(mask: np.ndarray) -> bytes:
    return cv2.imencode(".png", mask.astype(np.uint8) * 255)[1].tobytes()


def _from_mask(client, png: bytes, **fields):
    form = {"id": "lab-1", "outset_x": "70", "outset_y": "139", "target_x": "33.5", "target_y": "30.8", **fields}
    return client.post(f"{PHANTOMS}/from-mask", data=form, files={"image": ("mask.png", png, "image/png")})


def test_preview_draws_the_centreline_over_the_mask(client, runtime) -> None:
    mask = Phantom.default().vessel_mask
    r = client.post(f"{PHANTOMS}/from-mask/preview", files={"image": ("m.png", _png_bytes(mask), "image/png")})
    assert r.status_code == 200, r.text
    out = r.json()
    assert (out["height"], out["width"]) == mask.shape and out["vessel_px"] == int(mask.sum())
    img = cv2.imdecode(np.frombuffer(base64.b64decode(out["image"].split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
    red = (img[..., 2] > 200) & (img[..., 0] < 100)
    assert red.sum() == out["centerline_px"] > 100
    assert mask[red].all()  # the centreline lies inside the vessels
    assert np.array_equal(img.any(-1), mask)  # and the mask is drawn pixel for pixel
    assert _stored_ids(client) == ["default"]  # a preview stores nothing
    assert not list((runtime.settings.data_dir / "tmp").glob("phantom*"))  # nor leaves its temp file


def test_register_from_mask_skeletonizes_with_the_picked_outset_and_target(client) -> None:
    ref = Phantom.default()
    r = _from_mask(client, _png_bytes(ref.vessel_mask), name="bench phantom")
    assert r.status_code == 201, r.text
    got = r.json()
    assert got["id"] == "lab-1" and (got["height"], got["width"]) == ref.shape
    assert abs(got["target_x"] - 33.5) <= 1.5 and abs(got["target_y"] - 30.8) <= 1.5  # snapped to the skeleton
    assert _stored_ids(client) == ["default", "lab-1"]
    stored = cv2.imdecode(np.frombuffer(client.get(f"{PHANTOMS}/lab-1/mask.png").content, np.uint8), 0) > 127
    assert np.array_equal(stored, ref.vessel_mask)
    d = client.get(f"{PHANTOMS}/lab-1/definition").json()
    assert d["name"] == "bench phantom" and len(d["nodes"]) > 100
    # a delivery runs on it
    r = client.post("/api/v1/teleop/step", json={"phantom_id": "lab-1", "seed": 1, "actions": [0] * 5})
    assert r.status_code == 200 and r.json()["step"] == 5, r.status_code
    r = _from_mask(client, _png_bytes(ref.vessel_mask))  # the id is taken
    assert r.status_code == 409 and r.json()["error"]["field"] == "id"


@pytest.mark.parametrize(("fields", "field", "says"), [
    ({"target_x": "5", "target_y": "5"}, "target", "not inside a vessel"),
    ({"outset_x": "500"}, "outset", "not inside a vessel"),
    ({"target_x": "70", "target_y": "130"}, "target", "correct path"),  # 9 px from the outset: degenerate
    ({"outset_x": "nan"}, "outset_x", ""),
    ({"id": "../x"}, "id", ""),
])
def test_bad_outset_target_or_id_is_422_and_nothing_stored(client, fields: dict, field: str, says: str) -> None:
    r = _from_mask(client, _png_bytes(Phantom.default().vessel_mask), **fields)
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["field"] == field and says in err["message"], err
    assert _stored_ids(client) == ["default"]


def test_mask_image_is_bounded_before_it_is_decoded(client, monkeypatch) -> None:
    from backend.services import phantoms

    monkeypatch.setattr(phantoms, "MAX_MASK_PNG_BYTES", 2000)  # under the service's own body limit
    png = bytearray(_png_bytes(np.ones((8, 8), bool)))
    png[16:24] = (60000).to_bytes(4, "big") * 2  # a 60000 x 60000 header on a tiny file: 3.6 GB of pixels
    for data, code, says in [(bytes(png), 422, "60000x60000"), (b"GIF89a" + bytes(40), 422, "not a PNG"),
                             (_png_bytes(np.zeros((20, 20), bool)), 422, "no vessel pixels"),
                             (bytes(2001), 413, "more than 2000 bytes")]:
        r = _from_mask(client, data)
        assert r.status_code == code and says in r.json()["error"]["message"], r.text
        assert r.json()["error"]["field"] == "image"
    r = client.post(f"{PHANTOMS}/from-mask", data={"id": "x"})
    assert r.status_code == 422 and r.json()["error"]["field"] == "image"
    assert _stored_ids(client) == ["default"]


# ----------------------------------------------------------------------------- targets: teleop goes anywhere
SIDE_END = (92.5, 71.6)  # the default's dead end right of B2: two bifurcations from the inlet
ACTIONS = [0] * 18  # from seed 4 straight up the main vessel and right at B2: into the side end's branch


def test_targets_lists_the_own_target_first_then_vessel_ends(client) -> None:
    r = client.get(f"{PHANTOMS}/default/targets")
    assert r.status_code == 200, r.text
    ts = r.json()
    own = Phantom.default()
    assert ts[0]["own"] and (ts[0]["x"], ts[0]["y"]) == pytest.approx(own.target, abs=1e-3)
    assert len(ts) >= 4 and not any(t["own"] for t in ts[1:])
    assert all(t["bifurcations"] >= 2 and t["path_px"] >= 25 for t in ts)
    assert any(abs(t["x"] - SIDE_END[0]) < 1 and abs(t["y"] - SIDE_END[1]) < 1 for t in ts)
    assert client.get(f"{PHANTOMS}/nope/targets").status_code == 404


def _direct(runtime, target) -> list[float]:
    """The rewards of ACTIONS on the stored default phantom, the env driven directly (not by the service)."""
    from backend.services import phantoms
    from casog.sim.env import GuidewireDeliveryEnv

    with runtime.sessions() as db:
        env = GuidewireDeliveryEnv(phantoms.load(db, runtime.blobs, "default"))
    env.reset(seed=4, options=None if target is None else {"target": target})
    return [float(env.step(a)[1]) for a in ACTIONS]


def test_teleop_goes_to_the_chosen_target_and_the_episode_keeps_it(client, runtime) -> None:
    base = {"phantom_id": "default", "seed": 4, "actions": ACTIONS}
    own = client.post("/api/v1/teleop/step", json=base).json()
    there = client.post("/api/v1/teleop/step", json={**base, "target": list(SIDE_END)})
    assert there.status_code == 200, there.text
    there = there.json()
    assert own["own_target"] and not there["own_target"]
    assert there["target"] == pytest.approx(SIDE_END, abs=1.0)
    # the reward follows the target: the service's equals the env's sent there, and differs from the own's
    assert there["total_reward"] == pytest.approx(sum(_direct(runtime, SIDE_END)), abs=1e-4)
    assert own["total_reward"] == pytest.approx(sum(_direct(runtime, None)), abs=1e-4)
    assert there["done"] and there["outcome"] == "success"  # the side end reached: delivered
    assert not own["done"] and there["total_reward"] > own["total_reward"] + 20  # wrong branch for the own target

    r = client.post("/api/v1/teleop/save", json={**base, "target": list(SIDE_END), "operator_id": "op-t"})
    assert r.status_code == 201, r.text
    ep = client.get(f"/api/v1/episodes/{r.json()['episode_id']}").json()
    assert ep["meta"]["target"] == pytest.approx(there["target"], abs=1e-4)
    assert r.json()["total_reward"] == pytest.approx(there["total_reward"], abs=1e-4)
    assert r.json()["outcome"] == "success"
    again = client.post("/api/v1/teleop/save", json={**base, "operator_id": "op-t"})  # own target: another episode
    assert again.status_code == 201 and again.json()["episode_id"] != r.json()["episode_id"], again.text
    assert "target" not in client.get(f"/api/v1/episodes/{again.json()['episode_id']}").json()["meta"]

    # Demonstrate here from a state of that episode goes, unless told otherwise, where it went
    start = {"episode_id": r.json()["episode_id"], "t": 3}
    s = client.post("/api/v1/teleop/step", json={**base, "actions": [0], "start": start})
    assert s.status_code == 200, s.text
    assert s.json()["target"] == pytest.approx(there["target"], abs=1e-4) and not s.json()["own_target"]
    s = client.post("/api/v1/teleop/step", json={**base, "actions": [0], "start": start,
                                                  "target": list(Phantom.default().target)})
    assert s.status_code == 200 and s.json()["own_target"], s.text


@pytest.mark.parametrize("target", [[70.0, 139.0], [70.0, 130.0]])  # at the outset; 9 px from it
def test_a_target_the_phantom_cannot_take_is_422(client, target) -> None:
    for path in ("step", "save"):
        r = client.post(f"/api/v1/teleop/{path}", json={"phantom_id": "default", "seed": 7, "actions": [0],
                                                       "target": target, "operator_id": "op-t"})
        assert r.status_code == 422, r.text
        assert r.json()["error"]["field"] == "target" and "cannot take the target" in r.json()["error"]["message"]
    assert client.get("/api/v1/episodes").json()["total"] == 0


# ----------------------------------------------------------------------------- seen and unseen phantoms
def test_evaluations_name_their_phantom_set_and_the_gate_judges_the_deployments_phantoms(client, runtime) -> None:
    """A model without a dataset is deployed to the default phantom by default: evaluations elsewhere are
    shown beside it and never stand in for it (test_phantom_evaluation.py: a model with a dataset)."""
    from backend.services import registry
    from casog.sim.phantom_sets import HELD_OUT_PHANTOM_SEEDS
    from tests.backend.fakes import add_model

    mid = add_model(runtime)
    good = {"n_episodes": 50, "seeds": [0], "success_rate": 0.96, "torque_stop_rate": 0.0, "episode_reward_mean": 1.0}
    with runtime.sessions() as db:
        registry.add_evaluation(db, mid, {**good, "phantoms": [f"generated-{s}" for s in HELD_OUT_PHANTOM_SEEDS]})
        registry.add_evaluation(db, mid, {**good, "success_rate": 0.7, "phantoms": ["generated-3", "generated-12"]})
    m = client.get(f"/api/v1/models/{mid}").json()
    assert [(e["phantom_set"], len(e["phantoms"])) for e in m["evaluations"]] == [("held-out", 10), ("seen", 2)]
    assert m["gate"]["status"] == "not_evaluated" and m["gate"]["phantoms"] == ["default"]  # neither stands in
    with runtime.sessions() as db:
        registry.add_evaluation(db, mid, {**good, "success_rate": 0.5})
    m = client.get(f"/api/v1/models/{mid}").json()
    assert m["evaluations"][-1]["phantom_set"] == "default" and m["evaluations"][-1]["phantoms"] == []
    assert m["gate"]["status"] == "fail" and m["gate"]["evaluation_id"] == m["evaluations"][-1]["id"]


def test_a_dataset_spans_phantoms_and_targets_and_the_library_reads_them_back(client, tmp_path) -> None:
    """Demonstrations on two phantoms, one to another target, in one dataset: its export holds both
    phantoms and the target, and the library's loader resolves each episode's phantom and target."""
    import io
    import zipfile

    from casog.data.dataset import load_dataset
    from casog.data.transitions import episode_phantom

    assert client.post(PHANTOMS, json={"definition": Phantom.generate(3).to_json()}).status_code == 201
    ids = []
    for body in ({"phantom_id": "default", "seed": 4, "actions": ACTIONS, "target": list(SIDE_END)},
                 {"phantom_id": "generated-3", "seed": 1, "actions": [0, 0, 0]}):
        r = client.post("/api/v1/teleop/save", json={**body, "operator_id": "op-d"})
        assert r.status_code == 201, r.text
        ids.append(r.json()["episode_id"])
    ds = client.post("/api/v1/datasets", json={"name": "two phantoms", "episode_ids": ids})
    assert ds.status_code == 201, ds.text
    r = client.get(f"/api/v1/datasets/{ds.json()['id']}/export.zip")
    assert r.status_code == 200
    zipfile.ZipFile(io.BytesIO(r.content)).extractall(tmp_path / "export")
    [folder] = [p.parent.parent for p in (tmp_path / "export").rglob("phantoms/*.json")][:1]
    loaded = load_dataset(folder)
    assert set(loaded.phantoms) == {"default", "generated-3"}
    goes = sorted((ep.meta["phantom_id"], tuple(round(v, 1) for v in episode_phantom(ep, loaded.phantoms).target))
                  for ep in loaded.episodes)
    own3 = tuple(round(v, 1) for v in Phantom.generate(3).target)
    side = tuple(round(v, 1) for v in Phantom.default().with_target(SIDE_END).target)
    assert goes == sorted([("default", side), ("generated-3", own3)]), goes


@pytest.mark.parametrize(("path", "body"), [
    ("/api/v1/teleop/step", {"phantom_id": "default", "seed": 1, "actions": [], "target": [70.0, float("nan")]}),
    ("/api/v1/policy/sessions", {"phantom_id": "default", "target": [float("inf"), 30.0]}),
])
def test_a_non_finite_target_is_422_not_500(client, path: str, body: dict) -> None:
    import json

    r = client.post(path, content=json.dumps(body), headers={"Content-Type": "application/json"})  # NaN, Infinity
    assert r.status_code == 422, r.text  # the body is checked before anything else (no model is deployed here)
    assert r.json()["error"]["field"].startswith("body.target"), r.json()
