"""The policy endpoint's target (issue 29 A/B): ``POST /policy/sessions`` takes a target on its phantom and
answers which one it used; a model that sees the target (``observation="target"``) gets it marked as a
third channel on every step (``casog.sim.observation.target_mask``, the one drawing); a "paper" model gets
the two masks, as before.

Every test with ``client`` runs on SQLite and on PostgreSQL (``engine_kind`` in conftest).
"""

from __future__ import annotations

import base64
import json
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from backend.app import create_app
from backend.runtime import Runtime
from backend.services import registry
from casog.sim.actions import N_ACTIONS
from casog.sim.observation import obs_channels, target_mask
from casog.sim.phantom import Phantom
from tests.backend.conftest import make_settings

SEEN: list[tuple[np.ndarray, np.ndarray]] = []
"""(obs, prev_obs) of every call of a :class:`SeeingPolicy`, in order."""
SIDE_END = (92.5, 71.6)  # the default's dead end right of B2: a centreline node two bifurcations in
PASSING = {"n_episodes": 50, "seeds": [0], "success_rate": 0.96, "torque_stop_rate": 0.0, "episode_reward_mean": 1.0}


class SeeingPolicy:
    """A loader's policy that says what it sees, and records it."""

    image_shape = (140, 140)

    def __init__(self, observation: str):
        self.observation = observation

    def act(self, obs: np.ndarray, prev_obs: np.ndarray, prev_action: int) -> tuple[int, np.ndarray]:
        assert obs.shape == prev_obs.shape == (obs_channels(self.observation), 140, 140), obs.shape
        assert obs.dtype == np.uint8
        SEEN.append((obs.copy(), prev_obs.copy()))
        return 0, np.full(N_ACTIONS, 1 / N_ACTIONS)


def load_seeing(model_dir: str | Path, selection: str = "greedy", seed: int | None = None) -> SeeingPolicy:
    return SeeingPolicy(json.loads((Path(model_dir) / "config.json").read_text())["observation"])


@pytest.fixture
def runtime(db_url: str, tmp_path: Path):
    rt = Runtime(make_settings(db_url, tmp_path, policy_loader=f"{__name__}:load_seeing"))
    yield rt
    rt.close()


@pytest.fixture
def client(runtime: Runtime):
    SEEN.clear()
    with TestClient(create_app(runtime=runtime)) as c:
        yield c


def deploy(client, rt: Runtime, tmp_path: Path, observation: str) -> int:
    run = tmp_path / f"run-{observation}"
    run.mkdir()
    (run / "model.safetensors").write_bytes(f"weights {observation}".encode())
    (run / "config.json").write_text(json.dumps({"image_shape": [140, 140], "observation": observation}))
    with rt.sessions() as db:
        mid = registry.register(db, rt.blobs, rt.journal, run, name=observation, algorithm="casog", job_id=None,
                                dataset_id=None, metrics={}, training_hours=None).id
        registry.add_evaluation(db, mid, PASSING)
    r = client.post("/api/v1/deployments", json={"model_id": mid})
    assert r.status_code == 201, r.text
    return mid


def step(tip: tuple[float, float]) -> dict:
    ph = Phantom.default()
    wire = np.zeros(ph.shape, bool)
    wire[round(tip[1]), round(tip[0])] = True
    enc = lambda m: base64.b64encode(np.packbits(m.reshape(-1)).tobytes()).decode()  # noqa: E731
    return {"height": 140, "width": 140, "vessel_packed": enc(ph.vessel_mask), "wire_packed": enc(wire),
            "torque": 0.1, "tip_x": tip[0], "tip_y": tip[1]}


def test_target_model_sees_the_sessions_target_on_every_step(client, runtime, tmp_path) -> None:
    deploy(client, runtime, tmp_path, "target")
    r = client.post("/api/v1/policy/sessions", json={"phantom_id": "default", "target": [92.0, 72.0]})
    assert r.status_code == 201, r.text
    opened = r.json()
    assert opened["phantom_id"] == "default"
    target = tuple(opened["target"])
    assert target == pytest.approx(Phantom.default().with_target((92.0, 72.0)).target, abs=1e-3)  # its node
    assert target == pytest.approx(SIDE_END, abs=1.0)
    sid = opened["id"]
    assert client.get(f"/api/v1/policy/sessions/{sid}").json()["target"] == list(target)
    ph = Phantom.default()
    track = [(70.0, 130.0), (71.0, 116.0), (80.0, 108.0), (80.0, 93.0), (84.5, 82.0), (91.0, 74.0)]  # into B2's right
    for tip in track:
        assert client.post(f"/api/v1/policy/sessions/{sid}/act", json=step(tip)).status_code == 200
    want = target_mask((140, 140), target).astype(np.uint8)
    assert len(SEEN) == 1 + len(track)  # the deployment's test inference (zeros, three channels), then the steps
    assert not SEEN.pop(0)[0].any()
    for obs, prev in SEEN:
        assert np.array_equal(obs[2], want) and np.array_equal(prev[2], want)
        assert np.array_equal(obs[0], ph.vessel_mask)
    assert np.array_equal(SEEN[1][1][1], SEEN[0][0][1])  # o_{t-1}'s wire is the previous step's

    closed = client.post(f"/api/v1/policy/sessions/{sid}/close", json={"outcome": "stopped"}).json()
    assert closed["target"] == list(target)
    ep = client.get(f"/api/v1/episodes/{closed['episode_id']}").json()
    assert ep["meta"]["target"] == pytest.approx(list(target), abs=1e-4)
    # the rewards were recomputed from the tip track towards that target, not the phantom's own
    from casog.sim.physics import track_rewards

    tips = np.array([[s["tip_x"], s["tip_y"]] for s in ep["steps"]], np.float32)
    torque = np.full(len(tips), 0.1, np.float32)
    there, _ = track_rewards(ph.with_target(target), tips, torque, "stopped")
    own, _ = track_rewards(ph, tips, torque, "stopped")
    assert [s["reward"] for s in ep["steps"][:-1]] == pytest.approx(there.tolist(), abs=1e-4)
    assert there.tolist() != pytest.approx(own.tolist(), abs=1e-3)


def test_without_a_target_the_phantoms_own_is_used_and_marked(client, runtime, tmp_path) -> None:
    deploy(client, runtime, tmp_path, "target")
    opened = client.post("/api/v1/policy/sessions", json={"phantom_id": "default"}).json()
    own = Phantom.default().target
    assert opened["target"] == pytest.approx(list(own), abs=1e-3)
    r = client.post(f"/api/v1/policy/sessions/{opened['id']}/act", json=step((70.0, 128.0)))
    assert r.status_code == 200, r.text
    assert np.array_equal(SEEN[-1][0][2], target_mask((140, 140), tuple(opened["target"])).astype(np.uint8))
    closed = client.post(f"/api/v1/policy/sessions/{opened['id']}/close", json={"outcome": "stopped"}).json()
    assert closed["episode_id"] is None  # one step: no episode; nothing else to check there

    # a session without a phantom has no target: a target model cannot answer it (and says why)
    sid = client.post("/api/v1/policy/sessions", json={}).json()["id"]
    r = client.post(f"/api/v1/policy/sessions/{sid}/act", json=step((70.0, 128.0)))
    assert r.status_code == 422 and r.json()["error"]["field"] == "target", r.text
    assert client.post(f"/api/v1/policy/sessions/{sid}/act", json=step((70.0, 128.0))).status_code == 422  # not stuck


def test_paper_model_ignores_the_target(client, runtime, tmp_path) -> None:
    deploy(client, runtime, tmp_path, "paper")
    opened = client.post("/api/v1/policy/sessions", json={"phantom_id": "default", "target": list(SIDE_END)}).json()
    assert opened["target"] == pytest.approx(list(SIDE_END), abs=0.6)  # the answer still says where it goes
    for sid in (opened["id"], client.post("/api/v1/policy/sessions", json={}).json()["id"]):
        r = client.post(f"/api/v1/policy/sessions/{sid}/act", json=step((70.0, 128.0)))
        assert r.status_code == 200, r.text
    assert [obs.shape[0] for obs, _ in SEEN] == [2, 2, 2]  # the test inference too


@pytest.mark.parametrize(("body", "field", "says"), [
    ({"target": [92.0, 72.0]}, "target", "give its phantom_id"),
    ({"phantom_id": "default", "target": [70.0, 139.0]}, "target", "cannot take the target"),  # the outset
    ({"phantom_id": "default", "target": [70.0, 1e9]}, None, ""),  # outside every image
    ({"phantom_id": "default", "target": [1.0]}, None, ""),
])
def test_bad_targets_are_422_and_open_nothing(client, runtime, tmp_path, body: dict, field: str | None,
                                              says: str) -> None:
    deploy(client, runtime, tmp_path, "target")
    r = client.post("/api/v1/policy/sessions", content=json.dumps(body), headers={"Content-Type": "application/json"})
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert (field is None and err["field"].startswith("body.target")) or (err["field"] == field and says in err["message"])
    from backend import models

    with runtime.sessions() as db:
        assert db.query(models.PolicySession).count() == 0


def test_the_bridge_sends_the_target_and_the_simulator_delivers_there(client, runtime, tmp_path) -> None:
    from casog.bridge import SimulatedRobot, run_delivery

    deploy(client, runtime, tmp_path, "target")  # answers "forward" to everything
    robot = SimulatedRobot("default", seed=4, target=SIDE_END)  # from seed 4 straight on: into that dead end
    d = run_delivery(client, robot, "default", max_steps=40, target=SIDE_END)
    assert d.outcome == "success" and d.steps == 18, d
    goal = target_mask((140, 140), robot.env.target).astype(np.uint8)
    assert all(np.array_equal(obs[2], goal) for obs, _ in SEEN[1:])  # every step showed that target
    ep = client.get(f"/api/v1/episodes/{d.episode_id}").json()
    assert ep["meta"]["target"] == pytest.approx(list(robot.env.target), abs=1e-3)
    assert ep["outcome"] == "success" and ep["meta"]["rewards"] == "tip track"
    assert sum(s["reward"] for s in ep["steps"][:-1]) == pytest.approx(sum(robot.rewards), abs=1e-3)
