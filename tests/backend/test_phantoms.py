"""Phantoms as first-class records (issue 29 D): degenerate geometry refused, registering from a mask image.

Every test with ``client`` runs on SQLite and on PostgreSQL (``engine_kind`` in conftest).
"""

from __future__ import annotations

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
