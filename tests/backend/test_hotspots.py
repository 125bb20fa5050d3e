"""Demonstrate here (issue 11, item 4): the phantom's regions and states ranked by the stored TD errors of a
model, and teleoperation started at such a state, whose saved demonstration keeps where it started.

Every test with ``client`` runs on SQLite and on PostgreSQL (``engine_kind`` in conftest).
"""

from __future__ import annotations

import io

import numpy as np
import pytest

from backend.runtime import Runtime
from backend.services import hotspots, phantoms, registry
from casog.data.episode import Episode, episode_from_npz
from casog.sim.phantom import Phantom
from tests.backend.fakes import add_model, make_episode, upload

HOT, MODELS = "/api/v1/hotspots", "/api/v1/hotspots/models"
STEP, SAVE = "/api/v1/teleop/step", "/api/v1/teleop/save"
ACTIONS = [0, 0, 1, 0, 2, 0, 0, 3, 0, 5, 0, 0]  # a short delivery that stays inside the model (seed 7)


# ----------------------------------------------------------------------------- regions of a phantom
def test_regions_cut_each_branch_of_a_hand_built_tree() -> None:
    """A T: a 30 px trunk from the outset (bottom) to a bifurcation, a 20 px branch left to the target and
    a 20 px branch right. Pieces of 10 px: three on the trunk, two on each branch."""
    ph = Phantom.from_polylines("t", [([(40.0, 70.0), (40.0, 40.0)], 2.0), ([(40.0, 40.0), (20.0, 40.0)], 2.0),
                                      ([(40.0, 40.0), (60.0, 40.0)], 2.0)],
                                outset=(40.0, 70.0), target=(20.0, 40.0), shape=(80, 80))
    regs, node_region = hotspots.regions(ph, 10.0)
    assert sorted((g.branch, g.on_path, g.depth_start) for g in regs) == [
        (0, True, 0.0), (0, True, 10.0), (0, True, 20.0), (1, True, 30.0), (1, True, 40.0), (2, False, 30.0),
        (2, False, 40.0)]
    assert (node_region >= 0).all()  # every node in exactly one region
    by = {(g.branch, g.depth_start): g for g in regs}
    assert {g.on_path for (b, _), g in by.items() if b != 2} == {True} and not by[(2, 30.0)].on_path
    assert by[(1, 40.0)].label == "branch 1 (correct path), 40–50 px from the outset"
    assert by[(2, 30.0)].label.startswith("branch 2 (side branch), 30–")
    for g in regs:  # each piece is a chain within its 10 px, drawn from the node before it
        assert g.depth_end - g.depth_start <= 10.0 + 1e-6
        ends = np.asarray(g.points)
        assert len(ends) >= 2 and np.all(np.linalg.norm(np.diff(ends, axis=0), axis=1) <= 1.5)
    trunk_top = int(np.argmin(np.linalg.norm(ph.nodes - [40.0, 41.0], axis=1)))
    left = int(np.argmin(np.linalg.norm(ph.nodes - [25.0, 40.0], axis=1)))
    assert regs[node_region[trunk_top]].depth_start == 20.0 and regs[node_region[left]].branch == 1


# ----------------------------------------------------------------------------- ranking
def _episode(tips: list[tuple[float, float]], name: str) -> Episode:
    """An uploaded episode (no simulator seed) whose tips lie exactly at ``tips`` (len(tips) − 1 actions)."""
    ep = make_episode([0] * (len(tips) - 1), outcome="stopped", name=name)
    ep.tip = np.asarray(tips, dtype=np.float32)
    return ep


def _node(region: hotspots.Region, k: int) -> tuple[float, float]:
    """The k-th centreline node of the region (its points start with the node before it)."""
    return region.points[min(k, len(region.points) - 1)]


def test_ranking_of_two_regions_with_known_td_errors(client, runtime: Runtime) -> None:
    with runtime.sessions() as db:
        ph = phantoms.load(db, runtime.blobs, "default")
    regs, _ = hotspots.regions(ph)
    trunk = next(g for g in regs if g.branch == 0 and g.depth_start == 0.0)  # the first 10 px from the outset
    side = next(g for g in regs if not g.on_path and g.depth_start > 30)  # somewhere on a side branch
    a = _episode([_node(trunk, 1), _node(trunk, 3), _node(side, 2)], "a")
    b = _episode([_node(side, 1), _node(side, 2), _node(trunk, 2), _node(trunk, 4)], "b")
    ea, eb = upload(client, [a, b])["episode_ids"]
    model = add_model(runtime)
    with runtime.sessions() as db:  # |δ| on the trunk: 1, 3 (a) and 0.5 (b); on the side branch: 0.5, 0.25 (b)
        registry.store_td_errors(db, model, {f"{ea:06d}-a.npz": [1.0, -3.0], f"{eb:06d}-b.npz": [0.5, -0.25, -0.5]})

    r = client.get(HOT, params={"model_id": model, "phantom_id": "default"})
    assert r.status_code == 200, r.text
    h = r.json()
    assert h["n_steps"] == 5 and h["region_px"] == 10.0 and h["model_id"] == model
    first, second, *rest = h["regions"]
    assert (first["id"], first["n_steps"]) == (trunk.id, 3)
    assert first["mean_abs_td_error"] == pytest.approx(1.5) and first["max_abs_td_error"] == pytest.approx(3.0)
    assert (first["worst"]["episode_id"], first["worst"]["t"], first["worst"]["td_error"]) == (ea, 1, -3.0)
    assert (second["id"], second["n_steps"]) == (side.id, 2)
    assert second["mean_abs_td_error"] == pytest.approx(0.375) and second["max_abs_td_error"] == pytest.approx(0.5)
    assert (second["worst"]["episode_id"], second["worst"]["t"]) == (eb, 0)
    assert all(g["n_steps"] == 0 and g["mean_abs_td_error"] is None and g["worst"] is None for g in rest)
    assert len(h["regions"]) == len(regs) and {g["id"] for g in h["regions"]} == {g.id for g in regs}
    assert first["label"] == trunk.label and first["points"] == [list(p) for p in trunk.points]

    # states: largest |δ| first, one per episode unless told; ties by episode, then t
    s = h["states"]
    assert [(x["episode_id"], x["t"], x["td_error"]) for x in s] == [(ea, 1, -3.0), (eb, 0, 0.5)]
    assert (s[0]["tip_x"], s[0]["tip_y"]) == pytest.approx(_node(trunk, 3)) and s[0]["region_id"] == trunk.id
    assert s[1]["region_id"] == side.id
    assert not s[0]["replayable"] and s[0]["seed"] is None and "no simulator seed" in s[0]["why_not"]
    three = client.get(HOT, params={"model_id": model, "per_episode": 3}).json()["states"]
    assert [(x["episode_id"], x["t"]) for x in three] == [(ea, 1), (ea, 0), (eb, 0), (eb, 2), (eb, 1)]
    two = client.get(HOT, params={"model_id": model, "per_episode": 3, "limit": 2}).json()["states"]
    assert [(x["episode_id"], x["t"]) for x in two] == [(ea, 1), (ea, 0)]

    # another model's TD errors are its own; the page's model choices say how many steps each has
    other = add_model(runtime, "bc")
    assert client.get(HOT, params={"model_id": other}).json()["n_steps"] == 0
    assert [(m["id"], m["n_steps"]) for m in client.get(MODELS).json()] == [(model, 5)]
    assert client.get(MODELS, params={"phantom_id": "elsewhere"}).json() == []


def test_hotspots_validation(client, runtime: Runtime) -> None:
    model = add_model(runtime)
    r = client.get(HOT, params={"model_id": 999})
    assert r.status_code == 404 and r.json()["error"]["field"] == "model_id"
    r = client.get(HOT, params={"model_id": model, "phantom_id": "nope"})
    assert r.status_code == 404 and r.json()["error"]["field"] == "phantom_id"
    for bad in ({"limit": 0}, {"limit": 201}, {"per_episode": 0}, {"region_px": 1}, {"region_px": 101},
                {"phantom_id": "a/b"}, {"model_id": 0}):
        r = client.get(HOT, params={"model_id": model, **bad})
        assert r.status_code == 422, (bad, r.text)
    assert client.get(HOT).status_code == 422  # model_id is required


# ----------------------------------------------------------------------------- demonstrate here
def _arrays(client, episode_id: int) -> Episode:
    with np.load(io.BytesIO(client.get(f"/api/v1/episodes/{episode_id}/arrays.npz").content), allow_pickle=False) as z:
        return episode_from_npz(z)


def test_teleop_starts_at_a_ranked_state_and_the_demonstration_keeps_it(client, runtime: Runtime) -> None:
    saved = client.post(SAVE, json={"phantom_id": "default", "seed": 7, "actions": ACTIONS, "operator_id": "v1"})
    source = saved.json()["episode_id"]
    model = add_model(runtime)
    deltas = [0.1] * len(ACTIONS)
    deltas[5] = -2.0
    with runtime.sessions() as db:
        registry.store_td_errors(db, model, {f"{source:06d}-x.npz": deltas})
    top = client.get(HOT, params={"model_id": model}).json()["states"][0]
    assert (top["episode_id"], top["t"], top["replayable"], top["seed"], top["n_demonstrations"]) == (source, 5, True, 7, 0)

    # the simulator placed there is the delivery replayed to step 5: same frame, tip and torque
    start = {"episode_id": source, "t": 5}
    at = client.post(STEP, json={"phantom_id": "default", "seed": 7, "actions": [], "start": start})
    assert at.status_code == 200, at.text
    at = at.json()
    ref = client.post(STEP, json={"phantom_id": "default", "seed": 7, "actions": ACTIONS[:5]}).json()
    assert at["frame"] == ref["frame"] and (at["tip_x"], at["tip_y"]) == (top["tip_x"], top["tip_y"])
    assert (at["tip_x"], at["tip_y"], at["torque"]) == (ref["tip_x"], ref["tip_y"], ref["torque"])
    assert at["step"] == 0 and at["start"] == start and at["total_reward"] == 0
    # and goes on as it did: the rest of the actions reach the same end
    end = client.post(STEP, json={"phantom_id": "default", "seed": 7, "actions": ACTIONS[5:], "start": start}).json()
    full = client.post(STEP, json={"phantom_id": "default", "seed": 7, "actions": ACTIONS}).json()
    assert end["frame"] == full["frame"] and end["step"] == len(ACTIONS) - 5
    source_arrays = _arrays(client, source)
    assert end["total_reward"] == pytest.approx(float(source_arrays.rewards[5:].sum()), abs=1e-4)

    # the saved demonstration holds the volunteer's actions from there, and where it started
    mine = [0, 1, 0]
    r = client.post(SAVE, json={"phantom_id": "default", "seed": 7, "actions": mine, "start": start,
                                "operator_id": "v2"})
    assert r.status_code == 201, r.text
    demo = r.json()["episode_id"]
    ep = client.get(f"/api/v1/episodes/{demo}").json()
    assert (ep["start_episode_id"], ep["start_t"], ep["length"]) == (source, 5, 3)
    assert ep["meta"]["start"]["episode_id"] == source and ep["meta"]["start"]["t"] == 5
    listed = client.get("/api/v1/episodes", params={"operator": "v2"}).json()["items"][0]
    assert (listed["start_episode_id"], listed["start_t"]) == (source, 5)
    arrays = _arrays(client, demo)
    np.testing.assert_array_equal(arrays.wire[0], source_arrays.wire[5])
    np.testing.assert_array_equal(arrays.actions, mine)
    assert client.get(f"/api/v1/episodes/{source}").json()["start_episode_id"] is None  # the usual start
    again = client.post(SAVE, json={"phantom_id": "default", "seed": 7, "actions": mine, "start": start,
                                    "operator_id": "v2"})
    assert again.status_code == 200 and again.json()["episode_id"] == demo  # a retried save stores nothing new
    plain = client.post(SAVE, json={"phantom_id": "default", "seed": 7, "actions": mine, "operator_id": "v2"})
    assert plain.status_code == 201 and plain.json()["episode_id"] != demo  # another start: another delivery

    # the ranking counts it: at its state, and in the region where it started
    h = client.get(HOT, params={"model_id": model}).json()
    assert h["states"][0]["n_demonstrations"] == 1
    assert next(g for g in h["regions"] if g["id"] == top["region_id"])["n_demonstrations"] == 1
    assert sum(g["n_demonstrations"] for g in h["regions"]) == 1


def test_a_start_the_simulator_cannot_take_is_refused(client, runtime: Runtime) -> None:
    source = client.post(SAVE, json={"phantom_id": "default", "seed": 7, "actions": ACTIONS,
                                     "operator_id": "v1"}).json()["episode_id"]
    fake, forged = upload(client, [make_episode([0, 0, 0], outcome="stopped", name="f"),
                                   make_episode([0, 0, 0], outcome="stopped", name="g", seed=1, operator="volunteer-1")
                                   ])["episode_ids"]
    with runtime.sessions() as db:  # an episode that claims a seed it was not recorded with
        from backend import models

        row = db.get(models.Episode, forged)
        row.meta = {**row.meta, "seed": 7}
        db.commit()

    def step(start: dict, seed: int = 7):
        return client.post(STEP, json={"phantom_id": "default", "seed": seed, "actions": [], "start": start})

    refused = [
        (step({"episode_id": source, "t": 5}, seed=8), 422, "seed", "seed 7"),
        (step({"episode_id": source, "t": len(ACTIONS)}), 409, "start.t", "not a step"),
        (step({"episode_id": fake, "t": 1}), 409, "start.episode_id", "no simulator seed"),
        (step({"episode_id": forged, "t": 2}), 409, "start.episode_id", "does not replay"),
        (step({"episode_id": 99999, "t": 0}), 404, "start.episode_id", "does not exist"),
        (step({"episode_id": source, "t": -1}), 422, "body.start.t", None),
    ]
    for r, status, field, words in refused:
        assert r.status_code == status, r.text
        assert r.json()["error"]["field"] == field, r.text
        assert words is None or words in r.json()["error"]["message"], r.text
    n = client.get("/api/v1/episodes").json()["total"]
    r = client.post(SAVE, json={"phantom_id": "default", "seed": 7, "actions": [0], "operator_id": "v3",
                                "start": {"episode_id": forged, "t": 2}})
    assert r.status_code == 409 and client.get("/api/v1/episodes").json()["total"] == n  # nothing stored
