"""Phantoms on the platform (issue 29 D): the worker evaluates a model on its dataset's phantoms whatever
they are (here one registered from a mask image, with no generator seed), and the deployment gate judges
a model on the phantoms a deployment is for (by default its dataset's). SQLite and PostgreSQL."""

from __future__ import annotations

from collections.abc import Iterator

import cv2
import numpy as np
import pytest
from sqlalchemy import select

from backend import models
from backend.runtime import Runtime
from backend.services import registry
from casog.sim.phantom import Phantom
from casog.sim.phantom_sets import HELD_OUT_PHANTOM_SEEDS
from tests.backend.conftest import make_settings
from tests.backend.fakes import spec_steps
from tests.backend.test_gate import model_with
from tests.backend.test_jobs import done, queue_job, wait

SIDE_END = (92.5, 71.6)  # the default's dead end right of B2 (a target the mask phantom can take too)


def mask_phantom(client, pid: str = "bench-lab") -> dict:
    """A phantom registered from a mask image (the default's vessels), as the Phantoms page does."""
    png = cv2.imencode(".png", Phantom.default().vessel_mask.astype(np.uint8) * 255)[1].tobytes()
    form = {"id": pid, "outset_x": "70", "outset_y": "139", "target_x": "33.5", "target_y": "30.8"}
    r = client.post("/api/v1/phantoms/from-mask", data=form, files={"image": ("mask.png", png, "image/png")})
    assert r.status_code == 201, r.text
    return r.json()


def demonstrations_on(client, pid: str, targets: list) -> int:
    """One teleop demonstration on ``pid`` per target (None: the phantom's own) in a new dataset; → its id."""
    ids = []
    for i, target in enumerate(targets):
        body = {"phantom_id": pid, "seed": 4 + i, "actions": [0, 0, 0], "operator_id": "op-m",
                **({"target": list(target)} if target is not None else {})}
        r = client.post("/api/v1/teleop/save", json=body)
        assert r.status_code == 201, r.text
        ids.append(r.json()["episode_id"])
    r = client.post("/api/v1/datasets", json={"name": f"on {pid}", "episode_ids": ids})
    assert r.status_code == 201, r.text
    return r.json()["id"]


@pytest.fixture
def held_out_2(db_url: str, tmp_path) -> Iterator[Runtime]:
    rt = Runtime(make_settings(db_url, tmp_path, eval_held_out_episodes=2))
    yield rt
    rt.close()


def test_a_job_on_a_mask_phantom_is_evaluated_there_and_judged_there(held_out_2: Runtime, monkeypatch) -> None:
    """The worker runs `casog eval --phantoms-from` on the job's dataset folder: the (fake) trainer reads the
    phantoms and targets from it with the library, so the "seen" evaluations name exactly the mask phantom;
    the gate of a deployment that names no phantoms judges the model there, not on the default phantom."""
    from fastapi.testclient import TestClient

    from backend.app import create_app

    monkeypatch.setenv("FAKE_TRAINER_SLEEP", "0.01")
    runtime = held_out_2
    with TestClient(create_app(runtime=runtime)) as client:
        _job_on_a_mask_phantom(client, runtime)


def _job_on_a_mask_phantom(client, runtime: Runtime) -> None:
    mask_phantom(client)
    ds = demonstrations_on(client, "bench-lab", [None, SIDE_END])
    job = queue_job(client, ds, **spec_steps(2))
    runtime.queue.start_consumer()
    job = wait(client, job["id"], done)
    assert job["status"] == "succeeded" and job["error"] is None, job
    model = client.get(f"/api/v1/models/{job['model_id']}").json()
    evs = model["evaluations"]
    assert [(e["phantom_set"], e["selection"]) for e in evs] == [
        ("default", "greedy"), ("default", "sampled"), ("default", "controls"),
        ("seen", "greedy"), ("seen", "sampled"), ("seen", "controls"), ("held-out", "greedy")]
    seen = evs[3]
    assert seen["phantoms"] == ["bench-lab"]
    # two targets: about the default phantom's 3 deliveries in all, at least one per target (2 + 2)
    assert seen["n_episodes"] == 4 and [f["phantom"] for f in seen["per_phantom"]] == ["bench-lab"]
    assert seen["per_phantom"][0]["n_episodes"] == 4 and seen["success_rate"] == 1.0  # round(0.9 · 2) of 2
    gate = model["gate"]
    assert gate["phantoms"] == ["bench-lab"] and gate["evaluation_id"] == seen["id"]
    assert [f["phantom"] for f in gate["per_phantom"]] == ["bench-lab"]
    assert gate["reasons"] == ["4 evaluated deliveries on phantom 'bench-lab' < 20 (CASOG_DEPLOY_MIN_EPISODES)"]
    assert model["gate_sampled"]["evaluation_id"] == evs[4]["id"]
    assert evs[-1]["n_episodes"] == 2 * len(HELD_OUT_PHANTOM_SEEDS)  # CASOG_EVAL_HELD_OUT_EPISODES per phantom
    r = client.post("/api/v1/deployments", json={"model_id": model["id"]})
    assert r.status_code == 409 and "phantom 'bench-lab'" in r.json()["error"]["message"], r.text


def test_held_out_evaluation_is_a_setting(db_url: str, tmp_path, monkeypatch) -> None:
    """``CASOG_EVAL_HELD_OUT=false``: no held-out evaluation (its deliveries per phantom,
    ``CASOG_EVAL_HELD_OUT_EPISODES``, are checked in the test above)."""
    from fastapi.testclient import TestClient

    from backend.app import create_app

    monkeypatch.setenv("FAKE_TRAINER_SLEEP", "0.01")
    rt = Runtime(make_settings(db_url, tmp_path, eval_held_out=False, eval_selections=["greedy"]))
    try:
        with TestClient(create_app(runtime=rt)) as c:
            job = queue_job(c, demonstrations_on(c, mask_phantom(c)["id"], [None]), **spec_steps(2))
            rt.queue.start_consumer()
            job = wait(c, job["id"], done)
            assert job["status"] == "succeeded", job
            evs = c.get(f"/api/v1/models/{job['model_id']}").json()["evaluations"]
    finally:
        rt.close()
    assert [e["phantom_set"] for e in evs] == ["default", "seen"]
    assert make_settings(db_url, tmp_path).resolved_eval_held_out_episodes == 1  # 3 over the 10 phantoms, ≥ 1 each


def _on(phantoms: dict[str, tuple[int, int, int]]) -> dict:
    """An evaluation report over ``phantoms``: id -> (deliveries, successes, torque stops), one seed each."""
    per_seed = []
    for pid, (n, ok, torque) in phantoms.items():
        ends = ["success"] * ok + ["torque"] * torque + ["truncated"] * (n - ok - torque)
        per_seed.append({"seed": 0, "phantom": pid, "success_rate": ok / n, "backward_mean": 1.0, "backward_std": 0.0,
                         "reward_mean": 0.0, "reward_std": 0.0,
                         "deliveries": [{"seed": 0, "success": e == "success", "outcome": e, "steps": 9,
                                         "backward_steps": 0, "reward": 0.0} for e in ends]})
    n = sum(v[0] for v in phantoms.values())
    return {"n_episodes": n, "seeds": [0], "episode_reward_mean": 0.0, "phantoms": list(phantoms),
            "success_rate": sum(v[1] for v in phantoms.values()) / n,
            "torque_stop_rate": sum(v[2] for v in phantoms.values()) / n, "per_seed": per_seed}


def test_the_gate_judges_each_phantom_of_the_deployment(client, runtime: Runtime, tmp_path) -> None:
    """Default: the phantoms of the model's dataset. Each must reach the bar; a phantom the model was never
    evaluated on refuses it, named; a deployment may name its phantoms; an override is recorded as before."""
    mask_phantom(client)
    assert client.post("/api/v1/phantoms", json={"definition": Phantom.generate(3).to_json()}).status_code == 201
    ds = demonstrations_on(client, "bench-lab", [None])
    mid = model_with(runtime, tmp_path, None)
    with runtime.sessions() as db:
        db.get(models.Model, mid).dataset_id = ds
        db.commit()
    r = client.post("/api/v1/deployments", json={"model_id": mid})
    assert r.status_code == 409, r.text
    err = r.json()["error"]
    assert err["gate"]["status"] == "not_evaluated" and err["gate"]["phantoms"] == ["bench-lab"]
    assert "no evaluation in the simulator on phantom 'bench-lab'" in err["message"]
    with runtime.sessions() as db:  # good on the default phantom: not where this deployment goes
        registry.add_evaluation(db, mid, {"n_episodes": 50, "seeds": [0], "success_rate": 0.98,
                                          "torque_stop_rate": 0.0, "episode_reward_mean": 1.0})
        registry.add_evaluation(db, mid, _on({"bench-lab": (30, 21, 0), "generated-3": (30, 30, 0)}))
    r = client.post("/api/v1/deployments", json={"model_id": mid})
    assert r.status_code == 409
    assert "on phantom 'bench-lab': success rate 70.0 % < 90.0 % (CASOG_DEPLOY_MIN_SUCCESS)" in r.json()["error"]["message"]
    g = client.get(f"/api/v1/models/{mid}").json()["gate"]
    assert g["status"] == "fail" and g["phantoms"] == ["bench-lab"] and g["success_rate"] == pytest.approx(0.7)
    assert [(f["phantom"], f["n_episodes"]) for f in g["per_phantom"]] == [("bench-lab", 30)]
    # the gate shown for a deployment to named phantoms (the Models page's choice): as the deployment judges
    for q, status, where in (("?phantoms=generated-3", "pass", ["generated-3"]),
                             ("?phantoms=generated-3&phantoms=bench-lab&phantoms=generated-3", "fail", ["generated-3", "bench-lab"]),
                             ("", "fail", ["bench-lab"])):
        g = client.get(f"/api/v1/models/{mid}{q}").json()["gate"]
        listed = next(m for m in client.get(f"/api/v1/models{q}").json() if m["id"] == mid)["gate"]
        assert (g["status"], g["phantoms"]) == (status, where) and listed == g, q
    for bad, code in (("nowhere", 404), ("a/b", 422), ("x" * 101, 422)):
        assert client.get(f"/api/v1/models?phantoms={bad}").status_code == code, bad
    assert client.get("/api/v1/models?" + "&".join(["phantoms=default"] * 101)).status_code == 422
    # named phantoms: generated-3 passes (30 of 30); the default phantom too; with bench-lab it fails
    for phantoms, code in ((["generated-3"], 201), (["default", "generated-3"], 201), (["generated-3", "bench-lab"], 409)):
        r = client.post("/api/v1/deployments", json={"model_id": mid, "phantoms": phantoms})
        assert r.status_code == code, (phantoms, r.text)
    dep = client.get("/api/v1/deployments/current").json()
    assert dep["phantoms"] == ["default", "generated-3"] and dep["gate"] == "passed"
    # the robot: a delivery on a phantom this deployment is not for is refused, named; on one it is for, opens
    r = client.post("/api/v1/policy/sessions", json={"phantom_id": "bench-lab"})
    assert r.status_code == 409 and r.json()["error"]["field"] == "phantom_id", r.text
    assert "is for the phantoms ['default', 'generated-3'], not for 'bench-lab'" in r.json()["error"]["message"]
    for ok in ("generated-3", "default", None):
        r = client.post("/api/v1/policy/sessions", json={} if ok is None else {"phantom_id": ok})
        assert r.status_code == 201, (ok, r.text)
    # a phantom never evaluated on, or one that is not registered
    assert client.post("/api/v1/phantoms", json={"definition": Phantom.generate(4).to_json()}).status_code == 201
    r = client.post("/api/v1/deployments", json={"model_id": mid, "phantoms": ["generated-4"]})
    assert r.status_code == 409
    assert "no evaluation in the simulator on phantom 'generated-4'" in r.json()["error"]["message"]
    r = client.post("/api/v1/deployments", json={"model_id": mid, "phantoms": ["nowhere"]})
    assert r.status_code == 404 and r.json()["error"]["field"] == "phantoms"
    for bad in ([], ["x" * 101], ["a/b"], ["p"] * 101):
        r = client.post("/api/v1/deployments", json={"model_id": mid, "phantoms": bad})
        assert r.status_code == 422, (bad, r.text)
    # torque stops on one phantom refuse it, named, even when its success is high
    with runtime.sessions() as db:
        registry.add_evaluation(db, mid, _on({"bench-lab": (30, 28, 2)}))
    r = client.post("/api/v1/deployments", json={"model_id": mid})
    assert r.status_code == 409
    assert "on phantom 'bench-lab': torque stops in 6.7 % of deliveries > 2.0 %" in r.json()["error"]["message"]
    # the override path is as before: who and why recorded, with the phantoms judged
    r = client.post("/api/v1/deployments", json={"model_id": mid, "override_reason": "bench test, stop button manned"})
    assert r.status_code == 201 and r.json()["gate"] == "overridden" and r.json()["phantoms"] == ["bench-lab"]
    with runtime.sessions() as db:
        last = db.scalars(select(models.Deployment).order_by(models.Deployment.id.desc())).first()
        assert last.override_reason == "bench test, stop button manned" and last.override_by
        assert last.gate_report["phantoms"] == ["bench-lab"] and last.gate_report["per_phantom"][0]["n_episodes"] == 30
