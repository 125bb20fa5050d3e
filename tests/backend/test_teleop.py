"""Browser teleoperation: the control mapping, deterministic replay, and saving as a demonstration.

Every test with ``client`` runs on SQLite and on PostgreSQL (``engine_kind`` in conftest).
"""

from __future__ import annotations

import io

import numpy as np
import pytest

from backend.runtime import Runtime
from backend.schemas.teleop import TeleopInput
from backend.services import phantoms, teleop, tokens, uploads
from casog.data.episode import episode_from_npz
from casog.sim.actions import ACTION_NAMES
from casog.sim.env import GuidewireDeliveryEnv
from tests.backend.test_uploads import counts

STEP, SAVE = "/api/v1/teleop/step", "/api/v1/teleop/save"
ACTIONS = [0, 0, 1, 0, 2, 0, 0, 3, 0, 5, 0, 0]  # a short delivery that stays inside the model


def body(actions: list[int], seed: int = 7, **extra) -> dict:
    return {"phantom_id": "default", "seed": seed, "actions": actions, **extra}


def rollout(rt: Runtime, seed: int, actions: list[int]) -> dict[str, np.ndarray]:
    """The env driven directly (not through the service) on the phantom as the server stores it (its
    JSON rounds coordinates), the reference the service must match."""
    with rt.sessions() as db:
        env = GuidewireDeliveryEnv(phantoms.load(db, rt.blobs, "default"))
    obs, info = env.reset(seed=seed)
    out = {"wire": [obs[1].astype(bool)], "tip": [info["tip"]], "torque": [0.0], "on_path": [info["on_path"]],
           "rewards": []}
    for a in actions:
        obs, r, terminated, truncated, info = env.step(a)
        assert not (terminated or truncated)
        out["wire"].append(obs[1].astype(bool))
        out["tip"].append(info["tip"])
        out["torque"].append(info["torque"])
        out["on_path"].append(info["on_path"])
        out["rewards"].append(r)
    return {k: np.asarray(v) for k, v in out.items()}


# ----------------------------------------------------------------------------- the control mapping
@pytest.mark.parametrize(("left_y", "right_x", "r2", "expected"), [
    (-1.0, 0.0, False, "forward"),  # left stick up
    (1.0, 0.0, False, "backward"),
    (-0.2, 0.0, False, None),  # inside the deadzone: no step
    (0.0, -1.0, True, None),  # rotation alone is no action: it acts only while translating
    (-1.0, -1.0, False, "forward_slow_cw"),  # right stick left: clockwise (the paper's order)
    (-1.0, -1.0, True, "forward_fast_cw"),  # R2 held: fast
    (-0.9, 0.8, False, "forward_slow_ccw"),
    (-0.9, 0.8, True, "forward_fast_ccw"),
    (0.8, -0.5, True, "backward_fast_cw"),
    (0.6, 1.0, False, "backward_slow_ccw"),
    (-1.0, 0.3, True, "forward"),  # right stick inside the deadzone: R2 alone changes nothing
])
def test_gamepad_mapping(left_y: float, right_x: float, r2: bool, expected: str | None) -> None:
    a = teleop.action_for_input(TeleopInput(device="gamepad", left_y=left_y, right_x=right_x, r2=r2))
    assert (None if a is None else ACTION_NAMES[a]) == expected


@pytest.mark.parametrize(("keys", "expected"), [
    (["ArrowUp"], 0),
    (["w"], 0),
    (["ArrowDown"], 5),
    (["W", "Shift", "A"], 2),  # Shift turns "w" into "W": case does not matter
    (["ArrowUp", "ArrowRight"], 3),
    (["ArrowDown", "ArrowLeft"], 6),
    (["s", "d", "Shift"], 9),
    (["ArrowUp", "ArrowDown"], None),  # opposite keys cancel
    (["ArrowLeft"], None),
    (["Shift", "x"], None),
])
def test_keyboard_mapping(keys: list[str], expected: int | None) -> None:
    assert teleop.action_for_input(TeleopInput(device="keyboard", keys=keys)) == expected


# ----------------------------------------------------------------------------- step
def test_step_replays_deterministically(client, runtime: Runtime) -> None:
    a = client.post(STEP, json=body(ACTIONS))
    b = client.post(STEP, json=body(ACTIONS))
    assert a.status_code == 200, a.text
    a, b = a.json(), b.json()
    assert a == b  # frame, reward, tip, torque: all equal
    assert a["frame"].startswith("data:image/png;base64,")
    ref = rollout(runtime, 7, ACTIONS)
    assert a["step"] == len(ACTIONS) and a["actions"] == ACTIONS and a["appended"] is None
    assert a["reward"] == pytest.approx(ref["rewards"][-1])
    assert a["total_reward"] == pytest.approx(ref["rewards"].sum(), abs=1e-4)
    assert (a["tip_x"], a["tip_y"]) == pytest.approx(tuple(ref["tip"][-1]))
    assert a["torque"] == pytest.approx(ref["torque"][-1])
    assert not a["done"] and a["outcome"] is None

    # one more action from the buttons, from the keyboard, or in the list: the same state
    by_id = client.post(STEP, json=body(ACTIONS[:-1], action=ACTIONS[-1])).json()
    by_key = client.post(STEP, json=body(ACTIONS[:-1], input={"device": "keyboard", "keys": ["ArrowUp"]})).json()
    assert by_id["appended"] == by_key["appended"] == ACTIONS[-1] == 0
    assert by_id["frame"] == by_key["frame"] == a["frame"]
    assert {k: v for k, v in by_id.items() if k != "appended"} == {k: v for k, v in a.items() if k != "appended"}

    # another seed is another delivery; an input in the deadzone adds nothing and says why
    assert client.post(STEP, json=body(ACTIONS, seed=8)).json()["frame"] != a["frame"]
    idle = client.post(STEP, json=body(ACTIONS, input={"device": "gamepad", "left_y": 0.1})).json()
    assert idle["appended"] is None and idle["step"] == len(ACTIONS) and "left stick" in idle["note"]
    start = client.post(STEP, json=body([])).json()
    assert start["step"] == 0 and start["reward"] is None and start["total_reward"] == 0


def test_step_validation(client) -> None:
    r = client.post(STEP, json={**body(ACTIONS), "phantom_id": "no-such-phantom"})
    assert r.status_code == 404
    assert r.json()["error"]["field"] == "phantom_id" and "no-such-phantom" in r.json()["error"]["message"]
    for bad in ([0, 10], [0, -1], [0, "1"], [0, 1.5]):
        r = client.post(STEP, json=body(bad))
        assert r.status_code == 422 and r.json()["error"]["field"] == "body.actions.1", (bad, r.text)
    r = client.post(STEP, json=body([0] * 1001))
    assert r.status_code == 422 and r.json()["error"]["field"] == "body.actions"
    r = client.post(STEP, json=body([0], action=0, input={"device": "keyboard", "keys": ["w"]}))
    assert r.status_code == 422 and r.json()["error"]["field"] == "input"
    r = client.post(STEP, json=body([0], input={"device": "gamepad", "left_y": -3}))
    assert r.status_code == 422 and r.json()["error"]["field"].startswith("body.input.left_y")

    # pushing on until the delivery ends (torque), then one more: refused, naming the first extra action
    pushes = [0] * 200
    ended = client.post(STEP, json=body([]))
    for n in range(1, len(pushes) + 1):
        ended = client.post(STEP, json=body(pushes[:n]))
        if ended.status_code != 200 or ended.json()["done"]:
            break
    assert ended.status_code == 200 and ended.json()["done"] and ended.json()["outcome"], ended.text
    r = client.post(STEP, json=body(pushes[:n], action=0))
    assert r.status_code == 409 and r.json()["error"]["field"] == f"actions.{n}"
    assert "ended" in r.json()["error"]["message"]


# ----------------------------------------------------------------------------- save
def test_save_stores_the_env_rollout_as_a_demonstration(client, runtime: Runtime) -> None:
    devices = ["keyboard"] * 6 + ["gamepad"] * 6
    r = client.post(SAVE, json=body(ACTIONS, devices=devices, notes="first try", operator_id="vol-anna"))
    assert r.status_code == 201, r.text
    saved = r.json()
    assert saved["operator"] == "vol-anna" and saved["kind"] == "demonstration" and saved["created"]
    assert saved["outcome"] == "stopped" and saved["length"] == len(ACTIONS)
    # a retried save (the answer was lost on the way) stores nothing new and answers the same ids
    again = client.post(SAVE, json=body(ACTIONS, devices=devices, notes="first try", operator_id="vol-anna"))
    assert again.status_code == 200 and not again.json()["created"], again.text
    assert (again.json()["session_id"], again.json()["episode_id"]) == (saved["session_id"], saved["episode_id"])

    npz = client.get(f"/api/v1/episodes/{saved['episode_id']}/arrays.npz").content
    with np.load(io.BytesIO(npz), allow_pickle=False) as z:
        ep = episode_from_npz(z)
    ref = rollout(runtime, 7, ACTIONS)
    np.testing.assert_array_equal(ep.actions, ACTIONS)
    np.testing.assert_array_equal(ep.wire, ref["wire"])
    np.testing.assert_allclose(ep.rewards, ref["rewards"], rtol=1e-6)
    np.testing.assert_allclose(ep.tip, ref["tip"], rtol=1e-6)
    np.testing.assert_allclose(ep.torque, ref["torque"], rtol=1e-6)
    np.testing.assert_array_equal(ep.on_path, ref["on_path"])
    assert not ep.terminated and not ep.truncated
    assert ep.meta["source"] == "browser-teleop" and ep.meta["input_device"] == "mixed"
    assert ep.meta["step_devices"] == devices and ep.meta["seed"] == 7 and ep.meta["operator_id"] == "vol-anna"

    listed = client.get("/api/v1/episodes", params={"operator": "vol-anna"}).json()
    assert [e["id"] for e in listed["items"]] == [saved["episode_id"]]
    assert listed["items"][0]["length"] == len(ACTIONS)
    session = client.get(f"/api/v1/sessions/{saved['session_id']}").json()
    assert session["kind"] == "demonstration" and session["notes"] == "first try"
    assert session["operator"]["anon_id"] == "vol-anna"

    # a signed-in operator is the token's name, whatever the body says
    with runtime.sessions() as db:
        _, secret = tokens.create(db, "op-ben", ["read", "upload"])
        _, reader = tokens.create(db, "op-carl", ["read"])
    auth = {"Authorization": f"Bearer {secret}"}
    r = client.post(SAVE, json=body(ACTIONS[:4]), headers=auth)
    assert r.status_code == 201 and r.json()["operator"] == "op-ben", r.text
    assert client.get("/api/v1/episodes", params={"operator": "op-ben"}).json()["total"] == 1
    r = client.post(SAVE, json=body(ACTIONS[:4], operator_id="vol-anna"), headers=auth)
    assert r.status_code == 422 and r.json()["error"]["field"] == "operator_id"
    r = client.post(SAVE, json=body(ACTIONS[:4]), headers={"Authorization": f"Bearer {reader}"})
    assert r.status_code == 403
    assert client.post(STEP, json=body(ACTIONS[:4]), headers={"Authorization": f"Bearer {reader}"}).status_code == 200


def test_failed_saves_store_nothing(client, runtime: Runtime, monkeypatch) -> None:
    before = counts(runtime)
    refused = [
        (body(ACTIONS), 422, "operator_id"),  # no token and no operator
        (body([], operator_id="v"), 422, "body.actions"),
        (body([0, 12], operator_id="v"), 422, "body.actions.1"),
        (body(ACTIONS, devices=["keyboard"], operator_id="v"), 422, "devices"),
        (body(ACTIONS, devices=["joystick"] * len(ACTIONS), operator_id="v"), 422, "body.devices.0"),
        ({**body(ACTIONS, operator_id="v"), "phantom_id": "nope"}, 404, "phantom_id"),
        (body([0] * 200, operator_id="v"), 409, None),  # the delivery ends long before 200 pushes
    ]
    for b, status, field in refused:
        r = client.post(SAVE, json=b)
        assert r.status_code == status, (b["actions"][:3], r.text)
        if field is not None:
            assert r.json()["error"]["field"] == field
    assert counts(runtime) == before

    def fail(*_args):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(uploads, "_insert_steps", fail)  # after the blob and the session row are written
    with pytest.raises(RuntimeError):
        client.post(SAVE, json=body(ACTIONS, operator_id="v"))
    assert counts(runtime) == before
