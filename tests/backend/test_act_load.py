"""Robot control first (issue 10, point 6): ``/act`` records its steps off the request path, and no
served step is lost — on SQLite and on PostgreSQL. Latency is measured by ``bench/load.py``, not here."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from sqlalchemy import text

from backend.runtime import Runtime
from backend.schemas.sessions import SessionCreate
from backend.services import policy_sessions as ps
from backend.services import uploads
from backend.services.frames import Observation
from tests.backend.fakes import make_episode, npz_bytes
from tests.backend.test_policy import add_model, masks, packed


def _deploy(client, runtime: Runtime, tmp_path: Path) -> None:
    mid = add_model(runtime, tmp_path, action=1)
    assert client.post("/api/v1/deployments", json={"model_id": mid}).status_code == 201


def test_every_served_step_is_in_the_stored_episode_under_uploads(client, runtime: Runtime,
                                                                  tmp_path: Path) -> None:
    """Four robots step their deliveries while uploads store sessions of many rows: each closed
    delivery's episode holds every observation that was answered, in order, and nothing was lost."""
    _deploy(client, runtime, tmp_path)
    loaded = runtime.policy.current
    s = runtime.settings
    served: dict[str, list[int]] = {}
    errors: list[BaseException] = []
    stop = threading.Event()

    def robot(k: int) -> None:
        try:
            with runtime.sessions() as db:
                sid = ps.open_session(db, ps.PolicySessionCreate(phantom_id="default")).id
            served[sid] = []
            for t in range(12):
                with runtime.sessions() as db:
                    obs = Observation(*masks(k * 100 + t), torque=0.95 if t == 6 else 0.1)
                    out = ps.act(db, loaded, sid, obs, s.torque_threshold, s.retract_action, time.perf_counter(),
                                 runtime.recorder)
                served[sid].append(out["action"])
                assert out["t"] == t
        except BaseException as e:  # noqa: BLE001
            errors.append(e)

    def uploader() -> None:
        u = 0
        while not stop.is_set():
            files = [uploads.UploadedFile(f"u{u}-{e}.npz", npz_bytes(make_episode([0] * 60, seed=1000 * u + e)))
                     for e in range(3)]
            with runtime.sessions() as db:
                uploads.ingest_session(db, runtime.blobs, runtime.journal, SessionCreate(), files,
                                       uploads.Limits(10**7, 100, 10**8))
            u += 1

    up = threading.Thread(target=uploader)
    up.start()
    robots = [threading.Thread(target=robot, args=(k,)) for k in range(4)]
    for r in robots:
        r.start()
    for r in robots:
        r.join()
    stop.set()
    up.join()
    assert not errors, errors
    for sid, actions in served.items():
        closed = client.post(f"/api/v1/policy/sessions/{sid}/close", json={"outcome": "success"}).json()
        ep = client.get(f"/api/v1/episodes/{closed['episode_id']}").json()
        assert ep["length"] + 1 == len(actions) == 12
        assert [st["action"] for st in ep["steps"][:-1]] == actions[:-1]
        assert ep["meta"]["safety_steps"] == [6]
    assert runtime.recorder.lost == 0


def test_act_answers_while_the_database_is_locked_and_stores_it_after(client, runtime: Runtime,
                                                                       tmp_path: Path) -> None:
    """A writer holds the lock that the old ``/act`` needed for its step (SQLite: the database's write
    lock; PostgreSQL: the session's row): the steps are still answered, then stored once it is free."""
    _deploy(client, runtime, tmp_path)
    sid = client.post("/api/v1/policy/sessions", json={"phantom_id": "default"}).json()["id"]
    assert client.post(f"/api/v1/policy/sessions/{sid}/act", json=packed(*masks(0), 0.1)).status_code == 200
    runtime.recorder.flush()
    answers: list[int] = []
    blocker = runtime.engine.connect()
    try:
        if runtime.engine.dialect.name == "sqlite":
            blocker.exec_driver_sql("BEGIN IMMEDIATE")  # what an upload's transaction holds
            blocker.exec_driver_sql("UPDATE policy_sessions SET notes = 'locked' WHERE id = ?", (sid,))
        else:
            blocker.execute(text("SELECT id FROM policy_sessions WHERE id = :sid FOR UPDATE"), {"sid": sid})

        def steps() -> None:
            for k in range(1, 4):
                r = client.post(f"/api/v1/policy/sessions/{sid}/act", json=packed(*masks(k), 0.1))
                answers.append(r.status_code)

        th = threading.Thread(target=steps)
        th.start()
        th.join(120)  # a liveness guard, not a measurement: the old code waited for the lock here
        assert not th.is_alive() and answers == [200, 200, 200], answers
        assert client.get(f"/api/v1/policy/sessions/{sid}").json()["n_steps"] == 4  # pending counted
    finally:
        blocker.rollback()
        blocker.close()
    closed = client.post(f"/api/v1/policy/sessions/{sid}/close", json={"outcome": "aborted"}).json()
    ep = client.get(f"/api/v1/episodes/{closed['episode_id']}").json()
    assert ep["length"] == 3 and runtime.recorder.lost == 0


def test_pending_steps_are_stored_when_the_process_stops(client, runtime: Runtime, tmp_path: Path) -> None:
    """The runtime's close (the service's shutdown) flushes what its writer had not stored yet."""
    _deploy(client, runtime, tmp_path)
    sid = client.post("/api/v1/policy/sessions", json={"phantom_id": "default"}).json()["id"]
    for k in range(3):
        assert client.post(f"/api/v1/policy/sessions/{sid}/act", json=packed(*masks(k), 0.1)).status_code == 200
    runtime.recorder.close()
    with runtime.sessions() as db:
        assert [r.t for r in ps.steps(db, sid)] == [0, 1, 2]
        assert ps.get(db, sid).n_steps == 3


def test_a_session_closed_by_another_process_refuses_further_steps(client, runtime: Runtime,
                                                                   tmp_path: Path) -> None:
    """Closed by another API process (its own recorder): this one's next step is 409 and nothing more
    is stored, the close's episode holding what was stored before it."""
    _deploy(client, runtime, tmp_path)
    sid = client.post("/api/v1/policy/sessions", json={"phantom_id": "default"}).json()["id"]
    for k in range(2):
        assert client.post(f"/api/v1/policy/sessions/{sid}/act", json=packed(*masks(k), 0.1)).status_code == 200
    runtime.recorder.flush()
    other = Runtime(runtime.settings)
    try:
        with other.sessions() as db:
            sess = ps.close(db, other.blobs, other.journal, sid, "stopped", uploads.Limits(10**7, 10, 10**8),
                            other.recorder)
        assert sess.episode_id is not None
    finally:
        other.close()
    r = client.post(f"/api/v1/policy/sessions/{sid}/act", json=packed(*masks(5), 0.1))
    assert r.status_code == 409 and "closed" in r.json()["error"]["message"]
    assert client.get(f"/api/v1/episodes/{sess.episode_id}").json()["length"] == 1
