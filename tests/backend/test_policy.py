"""The policy endpoint: 503 without a model, packed masks and PNG frames, the torque safety flag,
hot swap (a failing model never replaces the serving one; in-flight requests finish), recorded steps."""

from __future__ import annotations

import base64
import json
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

from backend.runtime import Runtime
from backend.services import registry
from casog.sim.actions import N_ACTIONS


def add_model(rt: Runtime, tmp_path: Path, name: str = "casog", **fake) -> int:  # noqa: ANN003
    run = tmp_path / f"run-{name}-{len(list(tmp_path.glob('run-*')))}"
    run.mkdir()
    (run / "model.safetensors").write_bytes(b"weights " + json.dumps(fake).encode() + run.name.encode())
    (run / "config.json").write_text(json.dumps({"image_shape": [140, 140], "fake": fake}))
    with rt.sessions() as db:
        return registry.register(db, rt.blobs, rt.journal_dir, run, name=name, algorithm="casog", job_id=None,
                                 dataset_id=None, metrics={}, training_hours=None).id


def packed(vessel: np.ndarray, wire: np.ndarray, torque: float) -> dict:
    enc = lambda m: base64.b64encode(np.packbits(m.reshape(-1)).tobytes()).decode()  # noqa: E731
    return {"height": vessel.shape[0], "width": vessel.shape[1], "vessel_packed": enc(vessel),
            "wire_packed": enc(wire), "torque": torque}


def masks(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.random((140, 140)) < 0.2, rng.random((140, 140)) < 0.02


def test_no_model_is_503(client) -> None:  # noqa: ANN001
    r = client.post("/api/v1/policy/sessions", json={})
    assert r.status_code == 503 and "no model is deployed" in r.json()["error"]["message"]
    assert client.get("/readyz").json()["checks"]["policy"] == "none deployed"


def test_packed_masks_torque_safety_and_recording(client, runtime: Runtime, tmp_path: Path) -> None:  # noqa: ANN001
    mid = add_model(runtime, tmp_path, action=3)
    r = client.post("/api/v1/deployments", json={"model_id": mid})
    assert r.status_code == 201, r.text
    assert client.get("/readyz").json()["checks"]["policy"] == "serving casog:v1"
    sid = client.post("/api/v1/policy/sessions", json={"phantom_id": "default", "robot": "sim"}).json()["id"]
    v, w = masks()
    a0 = client.post(f"/api/v1/policy/sessions/{sid}/act", json=packed(v, w, 0.1))
    assert a0.status_code == 200, a0.text
    a0 = a0.json()
    assert (a0["t"], a0["action"], a0["action_name"], a0["safety"]) == (0, 3, "forward_slow_ccw", False)
    assert len(a0["probs"]) == N_ACTIONS and sum(a0["probs"]) == pytest.approx(1)
    assert a0["model_version"] == "casog:v1" and a0["server_ms"] >= a0["inference_ms"] > 0

    a1 = client.post(f"/api/v1/policy/sessions/{sid}/act", json=packed(v, w, 0.95)).json()
    assert (a1["t"], a1["action"], a1["action_name"], a1["safety"]) == (1, 5, "backward", True)
    assert "threshold" in a1["safety_reason"]

    bad = client.post(f"/api/v1/policy/sessions/{sid}/act", json={**packed(v, w, 0.1), "wire_packed": "AAAA"})
    assert bad.status_code == 422 and bad.json()["error"]["field"] == "wire_packed"

    client.post(f"/api/v1/policy/sessions/{sid}/act", json=packed(v, w, 0.2))
    closed = client.post(f"/api/v1/policy/sessions/{sid}/close", json={"outcome": "success"}).json()
    assert closed["status"] == "closed" and closed["episode_id"] is not None
    ep = client.get(f"/api/v1/episodes/{closed['episode_id']}").json()
    assert ep["length"] == 2 and [s["action"] for s in ep["steps"]] == [3, 5, None]
    assert ep["steps"][1]["torque"] == pytest.approx(0.95) and ep["meta"]["safety_steps"] == [1]
    listed = client.get("/api/v1/episodes", params={"kind": "autonomous"}).json()
    assert [e["id"] for e in listed["items"]] == [closed["episode_id"]]
    assert client.get("/api/v1/episodes").json()["total"] == 0  # demonstrations only by default
    assert client.post(f"/api/v1/policy/sessions/{sid}/act", json=packed(v, w, 0.1)).status_code == 409


def test_png_frame_goes_through_preprocess(client, runtime: Runtime, tmp_path: Path) -> None:  # noqa: ANN001
    import gymnasium

    import casog.sim  # noqa: F401 - registers the env
    from casog.sim import Phantom, preprocess

    env = gymnasium.make("casog/GuidewireDelivery-v0", phantom=Phantom.default())
    env.reset(seed=0)
    frame = env.unwrapped.render_frame()
    ok, png = cv2.imencode(".png", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    assert ok
    client.post("/api/v1/deployments", json={"model_id": add_model(runtime, tmp_path, action=1)})
    sid = client.post("/api/v1/policy/sessions", json={}).json()["id"]
    r = client.post(f"/api/v1/policy/sessions/{sid}/act", params={"torque": 0.05}, content=png.tobytes(),
                    headers={"Content-Type": "image/png"})
    assert r.status_code == 200, r.text
    assert r.json()["action_name"] == "forward_slow_cw" and not r.json()["safety"]
    from backend.services import policy_sessions

    with runtime.sessions() as db:
        [step] = policy_sessions.steps(db, sid)
    vessel, wire = preprocess(frame)
    assert np.array_equal(np.unpackbits(np.frombuffer(step.vessel_packed, np.uint8), count=140 * 140)
                          .reshape(140, 140).astype(bool), vessel)
    assert vessel.sum() > 500
    no_torque = client.post(f"/api/v1/policy/sessions/{sid}/act", content=png.tobytes(),
                            headers={"Content-Type": "image/png"})
    assert no_torque.status_code == 422 and no_torque.json()["error"]["field"] == "torque"
    junk = client.post(f"/api/v1/policy/sessions/{sid}/act", params={"torque": 0}, content=b"nope",
                       headers={"Content-Type": "image/jpeg"})
    assert junk.status_code == 422


def test_hot_swap(client, runtime: Runtime, tmp_path: Path) -> None:  # noqa: ANN001
    slow = add_model(runtime, tmp_path, action=0, sleep=0.6)
    assert client.post("/api/v1/deployments", json={"model_id": slow}).status_code == 201
    sid = client.post("/api/v1/policy/sessions", json={}).json()["id"]
    v, w = masks(1)

    for broken in ("load", "infer"):
        bad = add_model(runtime, tmp_path, "broken", broken=broken)
        r = client.post("/api/v1/deployments", json={"model_id": bad})
        assert r.status_code == 422 and "failed to load or to answer" in r.json()["error"]["message"], r.text
        assert client.get("/api/v1/deployments/current").json()["model_id"] == slow
    assert client.post("/api/v1/deployments", json={"model_id": 99999}).status_code == 404

    fast = add_model(runtime, tmp_path, action=2)
    answers: list[dict] = []
    in_flight = threading.Thread(target=lambda: answers.append(
        client.post(f"/api/v1/policy/sessions/{sid}/act", json=packed(v, w, 0.0)).json()))
    in_flight.start()
    while runtime.policy.current.policy.calls < 2:  # the in-flight request is inside the slow model
        threading.Event().wait(0.01)
    assert client.post("/api/v1/deployments", json={"model_id": fast}).status_code == 201
    in_flight.join()
    assert answers[0]["model_id"] == slow and answers[0]["action"] == 0  # finished on the old model
    after = client.post(f"/api/v1/policy/sessions/{sid}/act", json=packed(v, w, 0.0)).json()
    assert after["model_id"] == fast and after["action"] == 2 and after["t"] == 1
    models = {m["id"]: m for m in client.get("/api/v1/models").json()}
    assert models[fast]["deployed"] and not models[slow]["deployed"]


def test_another_process_follows_the_deployment(client, runtime: Runtime, tmp_path: Path) -> None:  # noqa: ANN001
    mid = add_model(runtime, tmp_path, action=4)
    client.post("/api/v1/deployments", json={"model_id": mid})
    other = Runtime(runtime.settings)  # a second API worker process
    try:
        with other.sessions() as db:
            loaded = other.policy.require(db)
        assert loaded.model_id == mid and loaded.label == "casog:v1"
    finally:
        other.close()


def test_hot_swap_under_concurrent_requests_fails_none(client, runtime: Runtime, tmp_path: Path) -> None:  # noqa: ANN001
    """Four bridges hammer /act while the deployment switches A → B → A: every request answers 200, each
    bridge sees the versions change in deployment order, and a request sent after a switch returned never
    gets the old model."""
    first = add_model(runtime, tmp_path, action=1, sleep=0.005)
    second = add_model(runtime, tmp_path, action=2, sleep=0.005)
    assert client.post("/api/v1/deployments", json={"model_id": first}).status_code == 201
    v, w = masks(2)
    body = packed(v, w, 0.1)
    stop = threading.Event()
    failures: list[str] = []
    seen: dict[int, list[tuple[float, int]]] = {}  # bridge -> (time the request was sent, model id)
    import time

    def bridge(i: int) -> None:
        sid = client.post("/api/v1/policy/sessions", json={}).json()["id"]
        seen[i] = []
        while not stop.is_set():
            sent = time.monotonic()
            r = client.post(f"/api/v1/policy/sessions/{sid}/act", json=body)
            if r.status_code != 200:
                failures.append(f"{r.status_code} {r.text}")
                continue
            a = r.json()
            if a["action"] != {first: 1, second: 2}[a["model_id"]]:
                failures.append(f"model {a['model_id']} answered action {a['action']}")
            seen[i].append((sent, a["model_id"]))

    threads = [threading.Thread(target=bridge, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()

    def until_each_bridge_answered(n: int) -> None:
        deadline = time.monotonic() + 30
        counts = {i: len(seen.get(i, [])) for i in range(4)}
        while any(len(seen.get(i, [])) < counts[i] + n for i in range(4)):
            assert time.monotonic() < deadline and not failures, failures[:3]
            time.sleep(0.01)

    switched: list[float] = []
    until_each_bridge_answered(5)
    for model_id in (second, first):
        assert client.post("/api/v1/deployments", json={"model_id": model_id}).status_code == 201
        switched.append(time.monotonic())
        until_each_bridge_answered(5)
    stop.set()
    for t in threads:
        t.join()
    assert failures == []
    for answers in seen.values():
        ids = [m for _, m in answers]
        changes = [m for k, m in enumerate(ids) if k == 0 or ids[k - 1] != m]
        assert changes == [first, second, first], changes
        # a request in flight during a switch may finish on the old model; one sent after it may not
        assert all(m == second for at, m in answers if switched[0] < at and at + 0.2 < switched[1])
        assert all(m == first for at, m in answers if at > switched[1])
