"""The robot bridge (``casog.bridge``) against the real service app (FastAPI TestClient, SQLite, the fake
policy and trainer of ``tests/backend``): safety stop, truncation, aborts, the stored episode with its
recomputed rewards and its TD errors; and the driver interface."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from casog.bridge import (
    ABORTED,
    BridgeError,
    Reading,
    RobotDriver,
    SimulatedRobot,
    drive_deliveries,
    load_driver,
    run_delivery,
)

pytest.importorskip("fastapi")

from backend.runtime import Runtime  # noqa: E402
from tests.backend.conftest import make_settings  # noqa: E402
from tests.backend.test_policy import add_model  # noqa: E402

FORWARD, BACKWARD = 0, 5


@pytest.fixture
def runtime(tmp_path: Path) -> Iterator[Runtime]:
    rt = Runtime(make_settings(f"sqlite:///{tmp_path / 'casog.db'}", tmp_path, max_frame_bytes=200_000))
    yield rt
    rt.close()


@pytest.fixture
def client(runtime: Runtime):
    from fastapi.testclient import TestClient

    from backend.app import create_app

    with TestClient(create_app(runtime=runtime)) as c:
        yield c


def deploy(client, runtime: Runtime, tmp_path: Path, action: int) -> int:
    mid = add_model(runtime, tmp_path, action=action)
    assert client.post("/api/v1/deployments", json={"model_id": mid}).status_code == 201
    return mid


def session(client, sid: str) -> dict:
    return client.get(f"/api/v1/policy/sessions/{sid}").json()


class Recording:
    """A driver around another that records the calls it gets (and can fail on purpose)."""

    def __init__(self, inner: RobotDriver, fail_at: int | None = None, error: BaseException | None = None,
                 big_frame_at: int | None = None):
        self.inner, self.fail_at, self.error, self.big_frame_at = inner, fail_at, error, big_frame_at
        self.calls: list[str] = []
        self.applied = 0

    def reset(self) -> Reading:
        self.calls.append("reset")
        return self.inner.reset()

    def apply(self, action: int) -> Reading:
        self.calls.append(f"apply {action}")
        self.applied += 1
        if self.applied == self.fail_at:
            raise self.error
        r = self.inner.apply(action)
        if self.applied == self.big_frame_at:  # a frame over the server's CASOG_MAX_FRAME_BYTES: 413
            r.frame = np.random.default_rng(0).integers(0, 256, (400, 400, 3), dtype=np.uint8)
        return r

    def stop(self) -> None:
        self.calls.append("stop")
        self.inner.stop()

    def close(self) -> None:
        self.inner.close()


def test_simulated_robot_is_a_driver_and_is_seeded() -> None:
    robot = SimulatedRobot(seed=3)
    assert isinstance(robot, RobotDriver) and robot.phantom_id == "default"
    r = robot.reset()
    assert r.frame.shape == (140, 140, 3) and r.frame.dtype == np.uint8 and r.ended is None
    assert 0 <= r.torque < 0.2 and r.tip is not None
    again = SimulatedRobot(seed=3).reset()
    assert np.array_equal(again.frame, r.frame) and again.tip == r.tip
    assert robot.reset().tip != r.tip  # the next delivery starts from seed + 1
    assert isinstance(load_driver("casog.bridge:SimulatedRobot", seed=1), SimulatedRobot)
    for bad in ("casog.bridge", "casog.bridge:Nope"):
        with pytest.raises(ValueError, match="--driver"):
            load_driver(bad)
    with pytest.raises(TypeError, match="lacks reset, apply, stop, close"):
        load_driver("casog.bridge:Reading", frame=None, torque=0.0)


def test_rewards_from_the_tip_track_are_the_simulators() -> None:
    """The reward replay of a tip track that the service scores deliveries with (one rule:
    ``casog.sim.physics.reward``) against the env's rewards, through the bridge's simulated robot."""
    from casog.sim.physics import track_rewards

    for seed in range(8):
        robot = SimulatedRobot(seed=seed)
        rng = np.random.default_rng(seed)
        readings = [robot.reset()]
        while readings[-1].ended is None:
            readings.append(robot.apply(int(rng.choice(10, p=[.3] + [.1] * 5 + [.05] * 4))))
        tip = np.array([r.tip for r in readings], dtype=np.float32)
        torque = np.array([r.torque for r in readings], dtype=np.float32)
        rewards, on_path = track_rewards(robot.env.phantom, tip, torque, readings[-1].ended)
        np.testing.assert_allclose(rewards, robot.rewards, atol=1e-3, err_msg=f"seed {seed}")
        assert on_path[0]


def test_safety_flag_stops_the_delivery(client, runtime: Runtime, tmp_path: Path) -> None:
    """Always forward on seed 0 builds torque against a wall: the server's 0.8 threshold answers the
    retract, the bridge executes it, posts the final state, stops the robot and closes as ``torque``."""
    mid = deploy(client, runtime, tmp_path, FORWARD)
    sim = SimulatedRobot(seed=0)
    robot = Recording(sim)
    d = run_delivery(client, robot, "default", max_steps=200, robot="sim")
    assert (d.outcome, d.safety_stops, d.model_ids) == ("torque", 1, [mid])
    assert robot.calls[-2:] == [f"apply {BACKWARD}", "stop"] and robot.calls.count("stop") == 1
    assert all(c == f"apply {FORWARD}" for c in robot.calls[1:-2]) and d.steps == len(robot.calls) - 2
    assert session(client, d.session_id).items() >= {"status": "closed", "outcome": "torque",
                                                     "episode_id": d.episode_id}.items()
    listed = client.get("/api/v1/episodes", params={"kind": "autonomous"}).json()
    assert [e["id"] for e in listed["items"]] == [d.episode_id]
    ep = client.get(f"/api/v1/episodes/{d.episode_id}").json()
    assert ep["length"] == d.steps and ep["outcome"] == "torque" and ep["meta"]["safety_steps"] == [d.steps - 1]
    assert ep["meta"]["rewards"] == "tip track"
    rewards = [s["reward"] for s in ep["steps"][:-1]]
    np.testing.assert_allclose(rewards, sim.rewards, atol=1e-3)  # recomputed on the server, as the env gave them
    assert ep["episode_reward"] == pytest.approx(sum(sim.rewards), abs=1e-2) and ep["episode_reward"] > 0
    torques = [s["torque"] for s in ep["steps"]]
    assert max(torques[:-2]) < 0.8 <= torques[-2] < 1.0  # the server's threshold, below the sim's own limit
    assert ep["steps"][0]["on_path"] and ep["terminated"]

    # The TD task queued on close: the fake trainer's `td` gives 0.1·(t+1) for every transition.
    assert runtime.queue.run_once()
    steps = client.get(f"/api/v1/episodes/{d.episode_id}", params={"td_model_id": mid}).json()["steps"]
    tds = [s["td_error"] for s in steps]
    assert tds[-1] is None and tds[:-1] == pytest.approx([0.1 * (t + 1) for t in range(d.steps)])
    assert runtime.queue.run_once() is False
    runtime.queue.enqueue_episode_td(d.episode_id)  # a task that runs twice stores once
    assert runtime.queue.run_once()
    again = client.get(f"/api/v1/episodes/{d.episode_id}", params={"td_model_id": mid}).json()["steps"]
    assert [s["td_error"] for s in again] == tds


def test_max_steps_truncates_and_summary(client, runtime: Runtime, tmp_path: Path) -> None:
    deploy(client, runtime, tmp_path, BACKWARD)  # backing out never ends a delivery
    robot = SimulatedRobot(seed=1)
    summary = drive_deliveries(client, robot, n=2, max_steps=4, progress=False)
    assert [(d.outcome, d.steps, d.safety_stops) for d in summary.deliveries] == [("truncated", 4, 0)] * 2
    assert robot.stops == 2 and summary.steps == 8 and summary.successes == 0
    assert "2 deliveries: 0 successful (truncated 2); 8 steps" in summary.text()
    listed = client.get("/api/v1/episodes", params={"kind": "autonomous"}).json()["items"]
    assert sorted(e["id"] for e in listed) == sorted(d.episode_id for d in summary.deliveries)
    assert all(e["length"] == 4 and e["truncated"] for e in listed)


def test_http_error_mid_delivery_stops_the_robot_and_closes_as_aborted(client, runtime: Runtime,
                                                                        tmp_path: Path) -> None:
    deploy(client, runtime, tmp_path, FORWARD)
    robot = Recording(SimulatedRobot(seed=0), big_frame_at=3)
    with pytest.raises(BridgeError) as e:
        run_delivery(client, robot, "default")
    assert e.value.status == 413 and "more than the limit" in str(e.value)  # the server's error.message
    assert robot.calls == ["reset", "apply 0", "apply 0", "apply 0", "stop"]
    [s] = client.get("/api/v1/episodes", params={"kind": "autonomous"}).json()["items"]
    assert s["outcome"] == ABORTED and s["length"] == 2  # o_0..o_2 were sent before the failing o_3


def test_ctrl_c_stops_the_robot_and_closes_as_aborted(client, runtime: Runtime, tmp_path: Path) -> None:
    deploy(client, runtime, tmp_path, FORWARD)
    robot = Recording(SimulatedRobot(seed=0), fail_at=2, error=KeyboardInterrupt())
    with pytest.raises(KeyboardInterrupt):
        run_delivery(client, robot, "default")
    assert robot.calls == ["reset", "apply 0", "apply 0", "stop"]
    [ep] = client.get("/api/v1/episodes", params={"kind": "autonomous"}).json()["items"]
    assert ep["outcome"] == ABORTED


def test_no_model_deployed_is_a_readable_error(client) -> None:
    robot = Recording(SimulatedRobot())
    with pytest.raises(BridgeError, match="503: no model is deployed"):
        run_delivery(client, robot, "default")
    assert robot.calls == []  # nothing moved: the session was never opened


def test_tip_query_parameters_are_checked(client, runtime: Runtime, tmp_path: Path) -> None:
    from casog.bridge import encode_png

    deploy(client, runtime, tmp_path, FORWARD)
    sid = client.post("/api/v1/policy/sessions", json={"phantom_id": "default"}).json()["id"]
    png = encode_png(SimulatedRobot().reset().frame)
    r = client.post(f"/api/v1/policy/sessions/{sid}/act", params={"torque": 0.1, "tip_x": 3.0}, content=png,
                    headers={"Content-Type": "image/png"})
    assert r.status_code == 422 and r.json()["error"]["field"] == "tip_x"


def test_cli_errors_are_readable() -> None:
    from typer.testing import CliRunner

    from casog.cli import app

    runner = CliRunner()
    down = runner.invoke(app, ["bridge", "--url", "http://127.0.0.1:9", "--quiet", "--timeout", "2"])
    assert down.exit_code == 1 and "cannot reach the service" in down.output
    bad = runner.invoke(app, ["bridge", "--driver", "no.such.module:Driver"])
    assert bad.exit_code == 2 and "no module named" in bad.output.lower()


def test_td_task_runs_on_a_redis_worker(tmp_path: Path) -> None:
    """With a Redis queue the API process only queues; a separate worker computes the TD errors."""
    import uuid

    import redis
    from fastapi.testclient import TestClient

    from backend.app import create_app
    from tests.backend.conftest import REDIS_URL

    try:
        redis.Redis.from_url(REDIS_URL).ping()
    except Exception as e:  # noqa: BLE001
        pytest.fail(f"Redis is not reachable at {REDIS_URL} ({e}); start it (.ci/run does)", pytrace=False)
    settings = make_settings(f"sqlite:///{tmp_path / 'casog.db'}", tmp_path, queue_url=REDIS_URL,
                             queue_name=f"casog-test-{uuid.uuid4().hex}")
    api_rt, worker_rt = Runtime(settings), Runtime(settings)
    try:
        with TestClient(create_app(runtime=api_rt)) as client:
            mid = deploy(client, api_rt, tmp_path, BACKWARD)
            d = run_delivery(client, SimulatedRobot(seed=2), "default", max_steps=3)
            assert api_rt.queue.pending() == 1
            assert worker_rt.queue.run_once()
            steps = client.get(f"/api/v1/episodes/{d.episode_id}", params={"td_model_id": mid}).json()["steps"]
            assert [s["td_error"] for s in steps] == pytest.approx([0.1, 0.2, 0.3, None])
    finally:
        api_rt.queue.huey.flush()
        worker_rt.close()
        api_rt.close()
