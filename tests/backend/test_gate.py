"""The deployment gate: a model reaches the policy endpoint only if its latest evaluation in the simulator
meets the thresholds from settings, or with an override whose who (token name and id) and why are
recorded and shown. SQLite and PostgreSQL (the override record is stored)."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import select

from backend import models
from backend.runtime import Runtime
from backend.services import registry
from tests.backend.conftest import make_settings

ADMIN = "gate-admin-token-" + "x" * 24


def bearer(token: str) -> dict:
    return {"Authorization": f"Bearer {token}"}


@pytest.fixture
def gated(db_url: str, tmp_path: Path) -> Iterator[tuple]:
    """A service requiring tokens, with the default gate (success ≥ 90 %, torque stops ≤ 2 %, ≥ 20
    deliveries); yields (client, runtime, a deploy-scoped token named "dr-okafor" and its id)."""
    from fastapi.testclient import TestClient

    from backend.app import create_app

    rt = Runtime(make_settings(db_url, tmp_path, environment="test", require_auth=True, admin_token=ADMIN))
    try:
        with TestClient(create_app(runtime=rt)) as c:
            r = c.post("/api/v1/tokens", json={"name": "dr-okafor", "scopes": ["read", "deploy"]}, headers=bearer(ADMIN))
            assert r.status_code == 201, r.text
            c.headers.update(bearer(r.json()["token"]))
            yield c, rt, r.json()["id"]
    finally:
        rt.close()


def model_with(rt: Runtime, tmp_path: Path, evaluation: dict | None, name: str = "casog") -> int:
    """A loadable (fake) model, with this evaluation stored (None: not evaluated)."""
    run = tmp_path / f"run-{name}-{len(list(tmp_path.glob('run-*')))}"
    run.mkdir()
    (run / "model.safetensors").write_bytes(b"weights " + run.name.encode())
    (run / "config.json").write_text(json.dumps({"image_shape": [140, 140], "fake": {"action": 1}}))
    with rt.sessions() as db:
        mid = registry.register(db, rt.blobs, rt.journal, run, name=name, algorithm="casog", job_id=None,
                                dataset_id=None, metrics={}, training_hours=None).id
        if evaluation is not None:
            registry.add_evaluation(db, mid, {"seeds": [0], "episode_reward_mean": 10.0, **evaluation})
    return mid


def deployments(rt: Runtime) -> list[models.Deployment]:
    with rt.sessions() as db:
        return list(db.scalars(select(models.Deployment).order_by(models.Deployment.id)))


GOOD = {"n_episodes": 50, "success_rate": 0.96, "torque_stop_rate": 0.0}


def test_a_model_below_the_threshold_is_refused_with_the_numbers(gated, tmp_path: Path) -> None:
    c, rt, _ = gated
    weak = model_with(rt, tmp_path, {"n_episodes": 50, "success_rate": 0.14, "torque_stop_rate": 0.0})
    r = c.post("/api/v1/deployments", json={"model_id": weak})
    assert r.status_code == 409, r.text
    err = r.json()["error"]
    assert err["code"] == "deployment_gate" and err["field"] == "override_reason"
    assert "success rate 14.0 % < 90.0 % (CASOG_DEPLOY_MIN_SUCCESS)" in err["message"]
    assert err["gate"]["status"] == "fail" and err["gate"]["success_rate"] == 0.14
    assert err["gate"]["thresholds"] == {"min_success": 0.9, "max_torque_stop_rate": 0.02, "min_episodes": 20}
    assert deployments(rt) == [] and c.get("/api/v1/deployments/current").json() is None  # nothing served
    g = c.get(f"/api/v1/models/{weak}").json()["gate"]
    assert g["status"] == "fail" and g["reasons"] == ["on phantom 'default': success rate 14.0 % < 90.0 % "
                                                     "(CASOG_DEPLOY_MIN_SUCCESS)"]
    assert (g["min_success"], g["n_episodes"], g["override"]) == (0.9, 50, None)


def test_each_threshold_and_a_missing_evaluation_refuse(gated, tmp_path: Path) -> None:
    c, rt, _ = gated
    cases = {
        "torque stops in 8.0 % of deliveries > 2.0 % (CASOG_DEPLOY_MAX_TORQUE_STOP_RATE)":
            {"n_episodes": 50, "success_rate": 0.92, "torque_stop_rate": 0.08},
        "3 evaluated deliveries on phantom 'default' < 20 (CASOG_DEPLOY_MIN_EPISODES)":
            {"n_episodes": 3, "success_rate": 1.0, "torque_stop_rate": 0.0},
        "the evaluation recorded no torque-stop rate":
            {"n_episodes": 50, "success_rate": 0.95},
        "the model has no evaluation in the simulator": None,
    }
    for why, evaluation in cases.items():
        mid = model_with(rt, tmp_path, evaluation)
        r = c.post("/api/v1/deployments", json={"model_id": mid})
        assert r.status_code == 409 and why in r.json()["error"]["message"], (why, r.text)
        assert c.get(f"/api/v1/models/{mid}").json()["gate"]["status"] == ("not_evaluated" if evaluation is None
                                                                            else "fail")
    assert deployments(rt) == []


def test_a_model_that_passes_is_deployed_and_the_record_says_so(gated, tmp_path: Path) -> None:
    c, rt, _ = gated
    good = model_with(rt, tmp_path, GOOD)
    assert c.get(f"/api/v1/models/{good}").json()["gate"]["status"] == "pass"
    r = c.post("/api/v1/deployments", json={"model_id": good})
    assert r.status_code == 201, r.text
    assert (r.json()["gate"], r.json()["override_by"]) == ("passed", None)
    [dep] = deployments(rt)
    with rt.sessions() as db:
        [ev] = db.scalars(select(models.Evaluation).where(models.Evaluation.model_id == good))
    assert (dep.model_id, dep.gate, dep.evaluation_id, dep.override_reason) == (good, "passed", ev.id, None)
    assert dep.gate_report["status"] == "pass" and dep.gate_report["success_rate"] == 0.96
    # the latest evaluation is the one judged: a worse one afterwards closes the gate again
    with rt.sessions() as db:
        registry.add_evaluation(db, good, {"n_episodes": 50, "seeds": [1], "success_rate": 0.5,
                                           "torque_stop_rate": 0.0, "episode_reward_mean": 0.0})
    assert c.post("/api/v1/deployments", json={"model_id": good}).status_code == 409


def test_an_override_needs_a_reason_and_records_who_and_why(gated, tmp_path: Path) -> None:
    c, rt, token_id = gated
    good = model_with(rt, tmp_path, GOOD)
    assert c.post("/api/v1/deployments", json={"model_id": good}).status_code == 201
    weak = model_with(rt, tmp_path, {"n_episodes": 50, "success_rate": 0.14, "torque_stop_rate": 0.04}, name="bc")
    for reason in (None, "", "   \n"):
        r = c.post("/api/v1/deployments", json={"model_id": weak, "override_reason": reason})
        assert r.status_code == 409 and r.json()["error"]["field"] == "override_reason", (reason, r.text)
    assert c.get("/api/v1/deployments/current").json()["model_id"] == good  # still serving the good one

    why = "bench test on the phantom; operator at the stop button"
    r = c.post("/api/v1/deployments", json={"model_id": weak, "override_reason": f"  {why} "})
    assert r.status_code == 201, r.text
    assert (r.json()["gate"], r.json()["override_by"], r.json()["override_reason"]) == ("overridden", "dr-okafor", why)
    assert c.get("/api/v1/deployments/current").json()["model_id"] == weak
    dep = deployments(rt)[-1]
    assert (dep.gate, dep.override_by, dep.override_token_id, dep.override_reason) == ("overridden", "dr-okafor",
                                                                                        token_id, why)
    assert dep.gate_report["status"] == "fail" and len(dep.gate_report["reasons"]) == 2  # success and torque

    shown = {m["id"]: m["gate"] for m in c.get("/api/v1/models").json()}
    assert shown[good]["status"] == "pass" and shown[good]["override"] is None
    g = shown[weak]
    assert g["status"] == "overridden" and g["success_rate"] == 0.14 and g["torque_stop_rate"] == 0.04
    assert (g["override"]["by"], g["override"]["token_id"], g["override"]["reason"]) == ("dr-okafor", token_id, why)


def test_a_token_without_the_deploy_scope_cannot_override(gated, tmp_path: Path) -> None:
    c, rt, _ = gated
    reader = c.post("/api/v1/tokens", json={"name": "reader", "scopes": ["read"]}, headers=bearer(ADMIN)).json()
    weak = model_with(rt, tmp_path, {"n_episodes": 50, "success_rate": 0.14, "torque_stop_rate": 0.0})
    r = c.post("/api/v1/deployments", json={"model_id": weak, "override_reason": "why not"},
               headers=bearer(reader["token"]))
    assert r.status_code == 403 and deployments(rt) == []


def test_thresholds_come_from_settings(db_url: str, tmp_path: Path) -> None:
    from fastapi.testclient import TestClient

    from backend.app import create_app

    rt = Runtime(make_settings(db_url, tmp_path, environment="test", require_auth=True, admin_token=ADMIN,
                               deploy_min_success=0.1, deploy_max_torque_stop_rate=0.5, deploy_min_episodes=3))
    try:
        with TestClient(create_app(runtime=rt), headers=bearer(ADMIN)) as c:
            mid = model_with(rt, tmp_path, {"n_episodes": 3, "success_rate": 0.14, "torque_stop_rate": 0.34})
            r = c.post("/api/v1/deployments", json={"model_id": mid})
            assert r.status_code == 201 and r.json()["gate"] == "passed", r.text
            assert c.get(f"/api/v1/models/{mid}").json()["gate"]["min_success"] == 0.1
    finally:
        rt.close()


def test_each_selection_is_judged_on_its_own_evaluation(gated, tmp_path: Path) -> None:
    """A model whose argmax loops (greedy 70 %) and whose draws from π deliver (sampled 96 %): a greedy
    deployment is refused, a sampled one passes on the sampled evaluation and is recorded as sampled."""
    c, rt, _ = gated
    mid = model_with(rt, tmp_path, {"n_episodes": 50, "success_rate": 0.7, "torque_stop_rate": 0.0})
    m = c.get(f"/api/v1/models/{mid}").json()
    assert (m["gate"]["status"], m["gate"]["selection"]) == ("fail", "greedy")
    assert m["gate_sampled"]["status"] == "not_evaluated"
    r = c.post("/api/v1/deployments", json={"model_id": mid, "selection": "sampled"})
    assert r.status_code == 409 and "no evaluation in the simulator with sampled actions" in r.json()["error"]["message"]
    with rt.sessions() as db:
        sampled = registry.add_evaluation(db, mid, {**GOOD, "seeds": [0], "episode_reward_mean": 10.0,
                                                    "selection": "sampled"}).id
    m = c.get(f"/api/v1/models/{mid}").json()
    assert m["gate"]["status"] == "fail" and (m["gate_sampled"]["status"], m["gate_sampled"]["evaluation_id"]) == \
        ("pass", sampled)
    assert c.post("/api/v1/deployments", json={"model_id": mid}).status_code == 409  # greedy still fails
    r = c.post("/api/v1/deployments", json={"model_id": mid, "selection": "sampled"})
    assert r.status_code == 201 and (r.json()["gate"], r.json()["selection"]) == ("passed", "sampled"), r.text
    [dep] = deployments(rt)
    assert (dep.selection, dep.evaluation_id, dep.gate_report["selection"]) == ("sampled", sampled, "sampled")
    m = c.get(f"/api/v1/models/{mid}").json()
    # the per-control mode is judged on its own deliveries too
    assert m["gate_controls"]["status"] == "not_evaluated"
    r = c.post("/api/v1/deployments", json={"model_id": mid, "selection": "controls"})
    assert r.status_code == 409 and "with per-control-mode actions" in r.json()["error"]["message"], r.text
    with rt.sessions() as db:
        controls = registry.add_evaluation(db, mid, {**GOOD, "seeds": [0], "episode_reward_mean": 10.0,
                                                     "selection": "controls"}).id
    assert c.get(f"/api/v1/models/{mid}").json()["gate_controls"]["evaluation_id"] == controls
    r = c.post("/api/v1/deployments", json={"model_id": mid, "selection": "controls"})
    assert r.status_code == 201 and (r.json()["gate"], r.json()["selection"]) == ("passed", "controls"), r.text
    assert c.post("/api/v1/deployments", json={"model_id": mid, "selection": "argmax"}).status_code == 422
    with rt.sessions() as db, pytest.raises(ValueError, match="selection"):
        registry.add_evaluation(db, mid, {**GOOD, "episode_reward_mean": 1.0, "selection": "argmax"})
