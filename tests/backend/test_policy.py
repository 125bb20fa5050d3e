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


def add_model(rt: Runtime, tmp_path: Path, name: str = "casog", **fake) -> int:
    run = tmp_path / f"run-{name}-{len(list(tmp_path.glob('run-*')))}"
    run.mkdir()
    (run / "model.safetensors").write_bytes(b"weights " + json.dumps(fake).encode() + run.name.encode())
    (run / "config.json").write_text(json.dumps({"image_shape": [140, 140], "fake": fake}))
    with rt.sessions() as db:
        mid = registry.register(db, rt.blobs, rt.journal, run, name=name, algorithm="casog", job_id=None,
                                dataset_id=None, metrics={}, training_hours=None).id
        registry.add_evaluation(db, mid, PASSING_EVALUATION)  # through the deployment gate (test_gate.py)
        return mid


PASSING_EVALUATION = {"n_episodes": 50, "seeds": [0], "success_rate": 0.96, "torque_stop_rate": 0.0,
                      "episode_reward_mean": 120.0}


def packed(vessel: np.ndarray, wire: np.ndarray, torque: float) -> dict:
    enc = lambda m: base64.b64encode(np.packbits(m.reshape(-1)).tobytes()).decode()  # noqa: E731
    return {"height": vessel.shape[0], "width": vessel.shape[1], "vessel_packed": enc(vessel),
            "wire_packed": enc(wire), "torque": torque}


def masks(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.random((140, 140)) < 0.2, rng.random((140, 140)) < 0.02


def test_no_model_is_503(client) -> None:
    r = client.post("/api/v1/policy/sessions", json={})
    assert r.status_code == 503 and "no model is deployed" in r.json()["error"]["message"]
    assert client.get("/readyz").json()["checks"]["policy"] == "none deployed"


def test_packed_masks_torque_safety_and_recording(client, runtime: Runtime, tmp_path: Path) -> None:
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


def test_png_frame_goes_through_preprocess(client, runtime: Runtime, tmp_path: Path) -> None:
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

    runtime.recorder.flush()  # what the writer does within its interval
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


def test_hot_swap(client, runtime: Runtime, tmp_path: Path) -> None:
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


def test_another_process_follows_the_deployment(client, runtime: Runtime, tmp_path: Path) -> None:
    mid = add_model(runtime, tmp_path, action=4)
    client.post("/api/v1/deployments", json={"model_id": mid})
    other = Runtime(runtime.settings)  # a second API worker process
    try:
        with other.sessions() as db:
            loaded = other.policy.require(db)
        assert loaded.model_id == mid and loaded.label == "casog:v1"
    finally:
        other.close()


def test_hot_swap_under_concurrent_requests_fails_none(client, runtime: Runtime, tmp_path: Path) -> None:
    """Four bridges hammer /act while the deployment switches A → B → A: every request answers 200, each
    bridge sees the versions change in deployment order, and a request sent after a switch returned never
    gets the old model.

    Ordering, not timing: each answer keeps when its request was sent and when its answer came back (one
    clock), each switch when its POST was sent and when it returned. A request in flight while a switch is
    in flight may be answered by either model; one sent after switch k returned and answered before switch
    k + 1 was sent must be answered by switch k's model, however slowly the machine runs."""
    import time

    first = add_model(runtime, tmp_path, action=1, sleep=0.005)
    second = add_model(runtime, tmp_path, action=2, sleep=0.005)
    assert client.post("/api/v1/deployments", json={"model_id": first}).status_code == 201
    v, w = masks(2)
    body = packed(v, w, 0.1)
    stop = threading.Event()
    answered = threading.Condition()
    failures: list[str] = []
    seen: dict[int, list[tuple[float, float, int]]] = {i: [] for i in range(4)}  # bridge -> (sent, back, model)

    def bridge(i: int) -> None:
        try:
            sid = client.post("/api/v1/policy/sessions", json={}).json()["id"]
            while not stop.is_set():
                sent = time.monotonic()
                r = client.post(f"/api/v1/policy/sessions/{sid}/act", json=body)
                back = time.monotonic()
                with answered:
                    if r.status_code != 200:
                        failures.append(f"{r.status_code} {r.text}")
                    elif (a := r.json())["action"] != {first: 1, second: 2}[a["model_id"]]:
                        failures.append(f"model {a['model_id']} answered action {a['action']}")
                    else:
                        seen[i].append((sent, back, a["model_id"]))
                    answered.notify_all()
                if failures:
                    return
        except BaseException as e:  # noqa: BLE001 - reported by the test, not lost in the thread
            with answered:
                failures.append(f"bridge {i}: {type(e).__name__}: {e}")
                answered.notify_all()

    threads = [threading.Thread(target=bridge, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()

    def until_each_bridge_answered(n: int) -> None:
        """Wait (on the answers, not a clock) until every bridge has n more; the bound only catches a hang."""
        with answered:
            counts = {i: len(a) for i, a in seen.items()}
            done = answered.wait_for(lambda: failures or all(len(seen[i]) >= counts[i] + n for i in seen),
                                     timeout=HANG_BOUND_S)
            assert done and not failures, (f"no {n} answers per bridge within {HANG_BOUND_S} s" if not done
                                           else failures[:3])

    switches: list[tuple[float, float, int]] = []  # (POST sent, POST returned, model deployed)
    try:
        until_each_bridge_answered(5)
        for model_id in (second, first):
            sent = time.monotonic()
            assert client.post("/api/v1/deployments", json={"model_id": model_id}).status_code == 201
            switches.append((sent, time.monotonic(), model_id))
            until_each_bridge_answered(5)
    finally:
        stop.set()
        for t in threads:
            t.join()
    assert failures == []
    for answers in seen.values():
        ids = [m for _, _, m in answers]
        changes = [m for k, m in enumerate(ids) if k == 0 or ids[k - 1] != m]
        assert changes == [first, second, first], changes
        for k, (_, returned, model_id) in enumerate(switches):
            next_sent = switches[k + 1][0] if k + 1 < len(switches) else float("inf")
            # a request in flight during a switch may finish on either model; one sent after it may not
            late = [(sent, back, m) for sent, back, m in answers if sent > returned and back < next_sent and m != model_id]
            assert late == [], (k, switches, late)


def test_a_sync_that_read_the_table_before_a_swap_does_not_undo_it(client, runtime: Runtime, tmp_path: Path,
                                                                   monkeypatch) -> None:
    """A request's sync reads the latest deployment (A); before it compares that with what it serves, a
    deployment of B in this process commits and switches. The sync must not load A back over B: that
    would serve the old model, after the switch returned, until the next sync."""
    a, b = add_model(runtime, tmp_path, action=1), add_model(runtime, tmp_path, action=2)
    assert client.post("/api/v1/deployments", json={"model_id": a}).status_code == 201
    read = registry.current_deployment
    raced: list[int] = []

    def read_then_swap(db):
        dep = read(db)
        if not raced:  # the swap lands between the sync's read and the rest of the sync, once
            raced.append(client.post("/api/v1/deployments", json={"model_id": b}).status_code)
        return dep

    monkeypatch.setattr(registry, "current_deployment", read_then_swap)
    with runtime.sessions() as db:
        runtime.policy.sync(db, force=True)
    assert raced == [201] and runtime.policy.current.model_id == b
    monkeypatch.setattr(registry, "current_deployment", read)
    sid = client.post("/api/v1/policy/sessions", json={}).json()["id"]
    v, w = masks(3)
    r = client.post(f"/api/v1/policy/sessions/{sid}/act", json=packed(v, w, 0.0)).json()
    assert (r["model_id"], r["action"]) == (b, 2)


HANG_BOUND_S = 300
"""How long a wait on answers may take before the test calls it a hang: a bound, far above what any
machine needs (a few seconds), so that a busy machine is never mistaken for a failure."""


def _recording(loaded) -> list[tuple[np.ndarray, np.ndarray, int]]:
    """Wrap a loaded fake policy so that each inference's (obs, prev_obs, prev_action) is kept."""
    seen: list[tuple[np.ndarray, np.ndarray, int]] = []
    inner = loaded.policy.act

    def act(obs, prev_obs, prev_action):
        seen.append((obs.copy(), prev_obs.copy(), prev_action))
        return inner(obs, prev_obs, prev_action)

    loaded.policy.act = act
    return seen


def _obs(seed: int, torque: float = 0.1):
    from backend.services.frames import Observation

    v, w = masks(seed)
    return Observation(v, w, torque)


def test_recorder_follows_another_process(client, runtime: Runtime, tmp_path: Path) -> None:
    """Two API processes on one database take turns on a delivery (each turn's steps stored by its writer
    before the other's, as the 0.5 s control period leaves time for): each answers with the o_{t-1},
    a_{t-1} the database holds, from its memory only when no other process answered in between."""
    import time

    from backend.services import policy_sessions as ps

    client.post("/api/v1/deployments", json={"model_id": add_model(runtime, tmp_path, action=3)})
    sid = client.post("/api/v1/policy/sessions", json={}).json()["id"]
    other = Runtime(runtime.settings)  # a second API worker process
    try:
        with runtime.sessions() as db:
            mine = runtime.policy.require(db)
        with other.sessions() as db:
            theirs = other.policy.require(db)
        seen_mine, seen_theirs = _recording(mine), _recording(theirs)
        s = runtime.settings

        def step(rt: Runtime, loaded, obs) -> dict:
            with rt.sessions() as db:
                out = ps.act(db, loaded, sid, obs, s.torque_threshold, s.retract_action, time.perf_counter(),
                             rt.recorder)
            rt.recorder.flush()  # the writer's turn (it would within its interval)
            return out

        o = [_obs(k, torque=0.95 if k == 2 else 0.1) for k in range(5)]
        assert step(runtime, mine, o[0])["t"] == 0
        assert step(runtime, mine, o[1])["t"] == 1  # from memory
        assert runtime.recorder.n_steps(sid) == 2
        assert step(other, theirs, o[2])["action"] == s.retract_action  # t = 2, elsewhere
        r3 = step(runtime, mine, o[3])  # this process says t = 2, the database 3: reloaded
        assert r3["t"] == 3
        r4 = step(runtime, mine, o[4])
        assert r4["t"] == 4
        expected = {1: (o[0], 3), 3: (o[2], s.retract_action), 4: (o[3], 3)}
        for k, (prev, prev_action) in expected.items():
            _, prev_obs, a = seen_mine[[0, 1, 3, 4].index(k)]
            assert np.array_equal(prev_obs, prev.stacked()) and a == prev_action, k
        _, prev_obs, a = seen_theirs[0]
        assert np.array_equal(prev_obs, o[1].stacked()) and a == 3

        with runtime.sessions() as db:  # the recorded steps chain as without any cache
            rows = ps.steps(db, sid)
        assert [r.t for r in rows] == [0, 1, 2, 3, 4]
        assert [r.action for r in rows] == [3, 3, s.retract_action, 3, 3]
        assert runtime.recorder.lost == other.recorder.lost == 0
    finally:
        other.close()


def test_recorder_reloads_when_the_database_moved_on(client, runtime: Runtime, tmp_path: Path) -> None:
    """A step written by another process straight into the database (n_steps advanced) is what the next
    request gets as o_{t-1}, a_{t-1}; a closed session is 409 whatever the cache holds."""
    from sqlalchemy import update

    from backend import models

    client.post("/api/v1/deployments", json={"model_id": add_model(runtime, tmp_path, action=1)})
    sid = client.post("/api/v1/policy/sessions", json={}).json()["id"]
    seen = _recording(runtime.policy.current)
    v0, w0 = masks(0)
    assert client.post(f"/api/v1/policy/sessions/{sid}/act", json=packed(v0, w0, 0.1)).json()["t"] == 0
    runtime.recorder.flush()
    v1, w1 = masks(1)
    with runtime.sessions() as db:  # another process answers step 1 (action 7)
        db.execute(update(models.PolicySession).where(models.PolicySession.id == sid).values(n_steps=2))
        db.add(models.PolicyStep(session_id=sid, t=1, model_id=None, action=7, probs=[0.1] * N_ACTIONS,
                                 torque=0.1, safety=False, height=140, width=140,
                                 vessel_packed=np.packbits(v1.reshape(-1)).tobytes(),
                                 wire_packed=np.packbits(w1.reshape(-1)).tobytes(), server_ms=1.0))
        db.commit()
    r = client.post(f"/api/v1/policy/sessions/{sid}/act", json=packed(*masks(2), 0.1)).json()
    assert r["t"] == 2
    _, prev_obs, prev_action = seen[-1]
    assert prev_action == 7 and np.array_equal(prev_obs, np.stack([v1, w1]).astype(np.uint8))
    assert runtime.recorder.n_steps(sid) == 3
    runtime.recorder.flush()
    with runtime.sessions() as db:  # closed elsewhere
        db.execute(update(models.PolicySession).where(models.PolicySession.id == sid).values(status="closed"))
        db.commit()
    r = client.post(f"/api/v1/policy/sessions/{sid}/act", json=packed(*masks(3), 0.1))
    assert r.status_code == 409 and "closed" in r.json()["error"]["message"]


def test_a_concurrent_step_is_409_and_the_chain_stays_right(client, runtime: Runtime, tmp_path: Path) -> None:
    """A request for a delivery whose step t is being answered (its inference running) gets 409 and
    records nothing; the one in flight is step t, and the next step chains on it."""
    import time

    from backend import models
    from backend.errors import Conflict
    from backend.services import policy_sessions as ps

    client.post("/api/v1/deployments", json={"model_id": add_model(runtime, tmp_path, action=2)})
    sid = client.post("/api/v1/policy/sessions", json={}).json()["id"]
    loaded = runtime.policy.current
    s = runtime.settings
    o = [_obs(k) for k in range(3)]

    def step(obs) -> dict:
        with runtime.sessions() as db:
            return ps.act(db, loaded, sid, obs, s.torque_threshold, s.retract_action, time.perf_counter(),
                          runtime.recorder)

    step(o[0])
    inner = loaded.policy.act
    refused = []

    def racing(obs, prev_obs, prev_action):
        loaded.policy.act = inner
        with pytest.raises(Conflict) as e:
            step(o[2])  # the concurrent request, during this one's inference
        refused.append(e.value)
        return inner(obs, prev_obs, prev_action)

    loaded.policy.act = racing
    assert step(o[1])["t"] == 1 and len(refused) == 1
    seen = _recording(loaded)
    assert step(o[2])["t"] == 2
    assert np.array_equal(seen[0][1], o[1].stacked())
    runtime.recorder.flush()
    with runtime.sessions() as db:
        assert [r.t for r in ps.steps(db, sid)] == [0, 1, 2]
        assert db.get(models.PolicySession, sid).n_steps == 3


def test_recorder_is_bounded(client, runtime: Runtime, tmp_path: Path) -> None:
    """At most ``size`` deliveries are held, the least recent with nothing pending dropped first; a
    dropped one is reloaded from the database when it comes back."""
    client.post("/api/v1/deployments", json={"model_id": add_model(runtime, tmp_path, action=1)})
    runtime.recorder.size = 2
    a, b, c, d = (client.post("/api/v1/policy/sessions", json={}).json()["id"] for _ in range(4))
    for sid in (a, b, c):
        assert client.post(f"/api/v1/policy/sessions/{sid}/act", json=packed(*masks(0), 0.1)).json()["t"] == 0
    runtime.recorder.flush()
    assert client.post(f"/api/v1/policy/sessions/{d}/act", json=packed(*masks(0), 0.1)).json()["t"] == 0
    assert len(runtime.recorder) == 2 and runtime.recorder.n_steps(a) is None and runtime.recorder.n_steps(d) == 1
    assert client.post(f"/api/v1/policy/sessions/{a}/act", json=packed(*masks(1), 0.1)).json()["t"] == 1


def test_a_sampled_deployment_draws_each_action_from_pi(client, runtime: Runtime, tmp_path: Path) -> None:
    """The fake policy puts 0.82 on action 3 and 0.02 on each other: greedy always answers 3; sampled
    answers 3 about 82 % of the time and another action otherwise, and says which it did."""
    mid = add_model(runtime, tmp_path, action=3)
    with runtime.sessions() as db:
        registry.add_evaluation(db, mid, {**PASSING_EVALUATION, "selection": "sampled"})
    v, w = masks()

    def served(n: int) -> list[dict]:
        sid = client.post("/api/v1/policy/sessions", json={}).json()["id"]
        out = [client.post(f"/api/v1/policy/sessions/{sid}/act", json=packed(v, w, 0.1)).json() for _ in range(n)]
        client.post(f"/api/v1/policy/sessions/{sid}/close", json={"outcome": "stopped"})
        return out

    assert client.post("/api/v1/deployments", json={"model_id": mid}).status_code == 201
    greedy = served(20)
    assert {a["action"] for a in greedy} == {3} and {a["selection"] for a in greedy} == {"greedy"}
    r = client.post("/api/v1/deployments", json={"model_id": mid, "selection": "sampled"})
    assert r.status_code == 201 and r.json()["selection"] == "sampled", r.text
    assert client.get("/api/v1/deployments/current").json()["selection"] == "sampled"
    sampled = served(60)
    actions = [a["action"] for a in sampled]
    assert {a["selection"] for a in sampled} == {"sampled"}
    # P(every one of 60 draws is 3) = 0.82^60 < 1e-5; P(fewer than half are 3) is smaller still
    assert any(a != 3 for a in actions) and actions.count(3) > 30
