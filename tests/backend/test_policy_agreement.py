"""Model vs human (issue 11, item 1): a model's greedy action and π at each step beside the recorded action,
its agreement per episode, computed by the worker in the TD pass and stored (per step and per episode);
the served probabilities and safety events of an autonomous delivery; the episode list sorted by
disagreement (item 3). Storage through the worker on SQLite and PostgreSQL."""

from __future__ import annotations

import uuid
from pathlib import Path

import numpy as np
import pytest

from backend import models
from backend.runtime import Runtime
from backend.services import registry
from tests.backend.fakes import add_model, make_episode, spec_steps, upload
from tests.backend.test_policy import add_model as add_served_model
from tests.backend.test_policy import masks, packed
from tests.waiting import wait_until

ONE_HOT = [[0.91 if a == k else 0.01 for a in range(10)] for k in range(10)]


def test_agreement_by_hand() -> None:
    # 4 steps, π's argmax 1, 1, 2, 3 against the recorded 1, 1, 2, 4: three agree, step 3 does not
    probs = [ONE_HOT[1], [0.05, 0.6, 0.35] + [0.0] * 7, ONE_HOT[2], ONE_HOT[3]]
    greedy = [max(range(10), key=p.__getitem__) for p in probs]
    assert greedy == [1, 1, 2, 3]
    assert registry.policy_agreement(greedy, [1, 1, 2, 4]) == (0.75, [3])
    assert registry.policy_agreement([0], [0]) == (1.0, [])
    with pytest.raises(ValueError, match="3 greedy actions for 4"):
        registry.policy_agreement([1, 1, 2], [1, 1, 2, 4])
    with pytest.raises(ValueError, match="no steps"):
        registry.policy_agreement([], [])


def _file(eid: int, greedy: list[int], probs: list[list[float]] | None = None) -> dict:
    return {f"{eid:06d}-ep.npz": {"greedy": greedy, "probs": probs or [ONE_HOT[a] for a in greedy]}}


def test_stored_and_served_by_the_api(client, runtime: Runtime) -> None:
    e1, e2 = upload(client, [make_episode([1, 1, 2, 4], seed=1, name="e1"),
                             make_episode([0, 5], seed=2, name="e2")])["episode_ids"]
    m = add_model(runtime)
    probs = [ONE_HOT[1], [0.05, 0.6, 0.35] + [0.0] * 7, ONE_HOT[2], ONE_HOT[3]]
    with runtime.sessions() as db:
        assert registry.store_policy_actions(db, m, _file(e1, [1, 1, 2, 3], probs)) == 4
        row = db.get(models.EpisodePolicySummary, (m, e1))
        assert (row.agreement, row.n_steps, row.n_disagree) == (0.75, 4, 1)

    r = client.get(f"/api/v1/episodes/{e1}/policy", params={"model_id": m})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["model"]["agreement"] == 0.75 and body["model"]["n_disagree"] == 1
    assert body["disagree_steps"] == [3]
    assert [(s["t"], s["action"], s["greedy"], s["agrees"]) for s in body["steps"]] == [
        (0, 1, 1, True), (1, 1, 1, True), (2, 2, 2, True), (3, 4, 3, False)]
    assert body["steps"][1]["probs"] == pytest.approx(probs[1]) and body["steps"][3]["greedy_name"]
    [listed] = client.get(f"/api/v1/episodes/{e1}/policy-models").json()
    assert (listed["id"], listed["agreement"], listed["n_steps"]) == (m, 0.75, 4)
    assert client.get(f"/api/v1/episodes/{e2}/policy-models").json() == []

    missing = client.get(f"/api/v1/episodes/{e2}/policy", params={"model_id": m})
    assert missing.status_code == 404 and missing.json()["error"]["field"] == "model_id"
    assert client.get(f"/api/v1/episodes/{e1}/policy", params={"model_id": 999999}).status_code == 404
    assert client.get(f"/api/v1/episodes/{e1}/policy").status_code == 422
    assert client.get("/api/v1/episodes/999999/policy-models").status_code == 404
    served = client.get(f"/api/v1/episodes/{e1}/served").json()  # a demonstration: nothing was served
    assert {k: served[k] for k in ("policy_session", "safety_steps", "steps")} == {
        "policy_session": None, "safety_steps": [], "steps": []}
    assert len(body["action_names"]) == 10 and body["action_names"][5] == "backward"

    with runtime.sessions() as db:  # stored again (a task that ran twice): replaced, not added
        assert registry.store_policy_actions(db, m, _file(e1, [1, 1, 2, 4])) == 4
        assert db.get(models.EpisodePolicySummary, (m, e1)).agreement == 1.0
    assert client.get(f"/api/v1/episodes/{e1}/policy", params={"model_id": m}).json()["disagree_steps"] == []


@pytest.mark.parametrize(("entry", "match"), [
    ({"greedy": [1, 1, 2], "probs": [ONE_HOT[1]] * 3}, "3 greedy actions for 4"),
    ({"greedy": [1, 1, 2, 10], "probs": [ONE_HOT[1]] * 4}, "outside 0..9"),
    ({"greedy": [1, 1, 2, 4], "probs": [ONE_HOT[1]] * 3}, "4 greedy actions but 3"),
    ({"greedy": [1, 1, 2, 4], "probs": [ONE_HOT[1]] * 3 + [[0.5] * 9]}, "10 probabilities"),
    ({"greedy": [1, 1, 2, 4], "probs": [ONE_HOT[1]] * 3 + [[float("nan")] * 10]}, "10 probabilities"),
    ({"greedy": "1124"}, "lists"),
])
def test_output_that_does_not_fit_is_refused_whole(client, runtime: Runtime, entry: dict, match: str) -> None:
    e1, e2 = upload(client, [make_episode([1, 1, 2, 4], seed=1, name="e1"),
                             make_episode([0, 5], seed=2, name="e2")])["episode_ids"]
    m = add_model(runtime)
    with runtime.sessions() as db, pytest.raises(ValueError, match=match):
        registry.store_policy_actions(db, m, {**_file(e2, [0, 0]), f"{e1:06d}-e1.npz": entry})
    with runtime.sessions() as db:
        assert db.get(models.EpisodePolicySummary, (m, e2)) is None  # nothing half-written


def wait_job(client, job_id: int) -> dict:
    """The job once it has left queued/running (polled; bounded only against a hang: tests/waiting.py)."""
    return wait_until(f"job {job_id} to finish", lambda: (job := client.get(f"/api/v1/jobs/{job_id}").json())[
        "status"] not in ("queued", "running") and job, every=0.1)


def test_the_worker_stores_pi_with_the_td_errors(client, runtime: Runtime, monkeypatch) -> None:
    """A job through the queue with the fake trainer, whose ``td`` gives greedy = the model's ``action``
    (here 0) at every step: e1 (0, 0, 5) agrees at 2 of 3 steps, e2 (0, 1, 0, 0) at 3 of 4."""
    e1, e2 = upload(client, [make_episode([0, 0, 5], seed=1, name="e1"),
                             make_episode([0, 1, 0, 0], seed=2, name="e2")])["episode_ids"]
    monkeypatch.setenv("FAKE_TRAINER_SLEEP", "0.01")
    ds = client.post("/api/v1/datasets", json={"name": f"ds-{uuid.uuid4().hex[:6]}"}).json()["id"]
    r = client.post("/api/v1/jobs", json={"algorithm": "casog", "dataset_id": ds, "preset": "smoke",
                                          "overrides": spec_steps(2), "seed": 1})
    assert r.status_code == 202, r.text
    runtime.queue.start_consumer()
    job = wait_job(client, r.json()["id"])
    assert job["status"] == "succeeded", job
    mid = job["model_id"]
    p1 = client.get(f"/api/v1/episodes/{e1}/policy", params={"model_id": mid}).json()
    assert p1["model"]["agreement"] == pytest.approx(2 / 3) and p1["disagree_steps"] == [2]
    assert [s["greedy"] for s in p1["steps"]] == [0, 0, 0] and p1["steps"][0]["probs"][0] == pytest.approx(0.91)
    p2 = client.get(f"/api/v1/episodes/{e2}/policy", params={"model_id": mid}).json()
    assert p2["model"]["agreement"] == pytest.approx(0.75) and p2["disagree_steps"] == [1]
    steps = client.get(f"/api/v1/episodes/{e1}", params={"td_model_id": mid}).json()["steps"]
    assert [s["td_error"] for s in steps] == pytest.approx([0.1, 0.2, 0.3, None])  # TD errors as before
    items = client.get("/api/v1/episodes", params={"sort": "disagreement", "order": "desc",
                                                   "td_model_id": mid}).json()["items"]
    assert [(e["id"], e["agreement"]) for e in items] == [(e1, pytest.approx(2 / 3)), (e2, 0.75)]


def test_autonomous_delivery_served_probabilities_safety_and_agreement(client, runtime: Runtime,
                                                                       tmp_path: Path) -> None:
    """A delivery served by a model that answers 3: step 1 is over the torque threshold, so the endpoint
    sent the retract (5). The TD task after the close stores that model's π: it disagrees at the safety step."""
    mid = add_served_model(runtime, tmp_path, action=3)
    assert client.post("/api/v1/deployments", json={"model_id": mid}).status_code == 201
    sid = client.post("/api/v1/policy/sessions", json={"phantom_id": "default", "robot": "sim"}).json()["id"]
    v, w = masks()
    for torque in (0.1, 0.95, 0.2):
        assert client.post(f"/api/v1/policy/sessions/{sid}/act", json=packed(v, w, torque)).status_code == 200
    eid = client.post(f"/api/v1/policy/sessions/{sid}/close", json={"outcome": "success"}).json()["episode_id"]

    served = client.get(f"/api/v1/episodes/{eid}/served").json()
    assert served["policy_session"] == sid and served["safety_steps"] == [1]
    assert [(s["t"], s["model_id"], s["action"], s["safety"]) for s in served["steps"]] == [
        (0, mid, 3, False), (1, mid, 5, True), (2, mid, 3, False)]
    assert all(len(s["probs"]) == 10 and sum(s["probs"]) == pytest.approx(1) for s in served["steps"])
    assert served["steps"][1]["torque"] == pytest.approx(0.95) and served["steps"][1]["action_name"] == "backward"

    assert client.get(f"/api/v1/episodes/{eid}/policy-models").json() == []
    assert runtime.queue.run_once()  # the TD task queued on close
    pi = client.get(f"/api/v1/episodes/{eid}/policy", params={"model_id": mid}).json()
    assert pi["model"]["agreement"] == 0.5 and pi["disagree_steps"] == served["safety_steps"]
    assert [(s["action"], s["greedy"]) for s in pi["steps"]] == [(3, 3), (5, 3)]


@pytest.fixture
def seeded(client) -> list[int]:
    return upload(client, [make_episode([0, 5, 5, 1], seed=1, name="e1"), make_episode([0, 2], seed=2, name="e2"),
                           make_episode([5, 5, 5], seed=3, name="e3"), make_episode([6], seed=4, name="e4")]
                  )["episode_ids"]


def test_sort_by_disagreement(client, runtime: Runtime, seeded) -> None:
    e1, e2, e3, e4 = seeded
    m, other = add_model(runtime, "casog"), add_model(runtime, "bc")
    with runtime.sessions() as db:  # agreement e1 0.5, e2 1.0, e3 1/3, e4 none
        registry.store_policy_actions(db, m, {**_file(e1, [0, 5, 0, 0]), **_file(e2, [0, 2]), **_file(e3, [5, 0, 0])})
        registry.store_policy_actions(db, other, _file(e4, [6]))

    def listed(**params) -> list[int]:
        r = client.get("/api/v1/episodes", params=params)
        assert r.status_code == 200, r.text
        return [e["id"] for e in r.json()["items"]]

    assert listed(sort="disagreement", order="desc", td_model_id=m) == [e3, e1, e2, e4]  # none: last
    assert listed(sort="disagreement", td_model_id=m) == [e2, e1, e3, e4]  # none: last both ways
    assert listed(sort="disagreement", td_model_id=other) == [e4, e1, e2, e3]
    page = client.get("/api/v1/episodes", params={"sort": "disagreement", "order": "desc", "td_model_id": m,
                                                  "limit": 2, "offset": 1}).json()
    assert [(e["id"], e["agreement"]) for e in page["items"]] == [(e1, 0.5), (e2, 1.0)]
    assert all(e["agreement"] is None for e in client.get("/api/v1/episodes").json()["items"])
    r = client.get("/api/v1/episodes", params={"sort": "disagreement"})
    assert r.status_code == 422 and r.json()["error"]["field"] == "td_model_id"


def test_what_the_worker_stores_from_each_kind_of_td_output(client, runtime: Runtime) -> None:
    """A model without Q (BC) writes π only; π that does not fit is a warning and leaves the TD errors stored;
    the formats from before π (``{"episodes": ...}``, and a bare ``{file: [...]}``) still store TD errors."""
    from backend.worker import _store_td_output

    [eid] = upload(client, [make_episode([0, 5], seed=1, name="e1")])["episode_ids"]
    fname = f"{eid:06d}-e1.npz"
    bc, casog, old, oldest = (add_model(runtime, n) for n in ("bc", "casog", "old", "oldest"))
    assert _store_td_output(runtime, bc, {"policy": _file(eid, [0, 0])}) == []
    warnings = _store_td_output(runtime, casog, {"episodes": {fname: [0.1, 0.2]}, "policy": _file(eid, [0])})
    assert len(warnings) == 1 and "1 greedy actions for 2" in warnings[0]
    assert _store_td_output(runtime, old, {"episodes": {fname: [0.3, 0.4]}}) == []
    assert _store_td_output(runtime, oldest, {fname: [0.5, 0.6]}) == []

    def td(m: int) -> list:
        return [s["td_error"] for s in client.get(f"/api/v1/episodes/{eid}", params={"td_model_id": m}).json()["steps"]]

    assert td(bc) == [None, None, None] and td(casog) == pytest.approx([0.1, 0.2, None])
    assert td(old) == pytest.approx([0.3, 0.4, None]) and td(oldest) == pytest.approx([0.5, 0.6, None])
    assert [m["id"] for m in client.get(f"/api/v1/episodes/{eid}/policy-models").json()] == [bc]
    assert client.get(f"/api/v1/episodes/{eid}/policy", params={"model_id": bc}).json()["model"]["agreement"] == 0.5


def test_the_viewer_reads_the_stored_greedy_actions(client, runtime: Runtime) -> None:
    from backend.viewer import data

    [eid] = upload(client, [make_episode([1, 1, 2, 4], seed=1, name="e1")])["episode_ids"]
    m, bare = add_model(runtime), add_model(runtime, "bc")
    with runtime.sessions() as db:
        registry.store_policy_actions(db, m, _file(eid, [1, 1, 2, 3]))
        got = data.load_episode(db, runtime.blobs, eid, m)
        without = data.load_episode(db, runtime.blobs, eid, bare)
    np.testing.assert_array_equal(got.greedy[:4], [1, 1, 2, 3])
    assert np.isnan(got.greedy[4]) and got.agreement == 0.75  # the final observation has no action
    assert without.greedy is None and without.agreement is None


def test_real_td_output_is_stored_as_the_policy_serves_it(client, runtime: Runtime, tmp_path: Path) -> None:
    """The library's ``casog td --json`` report of a real (smoke) model on the service's exported dataset fits
    the registry's checks, and what is stored is what ``casog.train.policy.Policy`` would have answered."""
    from backend.services import datasets, phantoms
    from backend.worker import _store_td_output
    from casog.demos.generate import volunteer_episodes
    from casog.demos.volunteers import VOLUNTEERS
    from casog.train import load_policy, make_config, train
    from casog.train.td import episode_report

    eps = volunteer_episodes(seed=0, volunteers=VOLUNTEERS[:1], deliveries=2)
    ids = upload(client, eps)["episode_ids"]
    ds = client.post("/api/v1/datasets", json={"name": "real", "episode_ids": ids}).json()["id"]
    with runtime.sessions() as db:
        folder = datasets.export_folder(db, runtime.blobs, ds, tmp_path / "data")
    train(make_config("casog", "smoke", rl_steps=4), folder, tmp_path / "model", progress=False)
    m = add_model(runtime)
    assert _store_td_output(runtime, m, episode_report(tmp_path / "model", folder, device="cpu")) == []

    policy = load_policy(tmp_path / "model")
    for eid, ep in zip(ids, eps, strict=True):
        got = client.get(f"/api/v1/episodes/{eid}/policy", params={"model_id": m}).json()
        with runtime.sessions() as db:
            vessel = phantoms.vessel_mask(runtime.blobs, phantoms.get_row(db, ep.meta["phantom_id"]))
        obs = np.stack([np.broadcast_to(vessel, ep.wire.shape), ep.wire], 1).astype(np.uint8)  # (T+1, 2, H, W)
        actions, probs = policy.act_batch(obs[:-1], np.concatenate([obs[:1], obs[:-2]]),
                                          np.concatenate([[-1], ep.actions[:-1]]))
        assert [s["greedy"] for s in got["steps"]] == actions.tolist()
        np.testing.assert_allclose([s["probs"] for s in got["steps"]], probs, atol=1e-5)
        agree = float(np.mean(actions == ep.actions))
        assert got["model"]["agreement"] == pytest.approx(agree)
        assert got["disagree_steps"] == np.flatnonzero(actions != ep.actions).tolist()
