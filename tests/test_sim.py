"""The simulator: env API, each reward term on constructed situations, the mirrored-roll ambiguity,
determinism, camera preprocessing, phantoms."""

from __future__ import annotations

import math

import cv2
import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import casog.sim  # noqa: F401 - registers the env
from casog.sim import ENV_ID, GuidewireDeliveryEnv, Phantom, PhantomError, iou, preprocess
from casog.sim.actions import ACTIONS, START_ACTION, action_index
from casog.sim.physics import deflection

FORWARD, BACKWARD = action_index(1, 0), action_index(-1, 0)


@pytest.fixture(scope="module")
def phantom() -> Phantom:
    return Phantom.default()


def make(phantom, **kw) -> GuidewireDeliveryEnv:
    env = GuidewireDeliveryEnv(phantom, **kw)
    env.reset(seed=0)
    return env


def child_towards(phantom, node, on_path: bool) -> int:
    return next(c for c in phantom.tree.children[node] if bool(phantom.tree.on_path[c]) == on_path)


def nodes_before(phantom, node, k) -> int:
    for _ in range(k):
        node = int(phantom.tree.parent[node])
    return node


def test_action_table():
    assert len(ACTIONS) == 10 and START_ACTION == 10
    assert [a.index for a in ACTIONS] == list(range(10))
    assert {a.translation for a in ACTIONS[:5]} == {1} and {a.translation for a in ACTIONS[5:]} == {-1}
    assert ACTIONS[action_index(-1, 2)].name == "backward_fast_cw"


def test_env_checker_and_spaces(phantom):
    env = gym.make(ENV_ID)
    check_env(env.unwrapped)
    assert env.observation_space.shape == (2, 140, 140) and env.observation_space.dtype == np.uint8
    assert env.action_space.n == 10
    obs, info = env.reset(seed=3)
    assert obs.dtype == np.uint8 and set(np.unique(obs)) <= {0, 1}
    assert (obs[0] == phantom.vessel_mask).all()
    for key in ("tip", "roll", "torque", "on_path", "distance", "success", "reward_terms"):
        assert key in info


def test_initial_state_within_10_to_15_px(phantom):
    env = GuidewireDeliveryEnv(phantom)
    rolls = []
    for seed in range(40):
        _, info = env.reset(seed=seed)
        assert 10 - 1 <= info["inserted_px"] <= 15 + 1
        assert info["on_path"]
        rolls.append(info["roll"])
    assert np.std(rolls) > 1.2  # uniform on the circle has std ~1.8


def test_determinism_under_seed(phantom):
    def rollout(seed):
        env = gym.make(ENV_ID)
        obs, _ = env.reset(seed=seed)
        out = [obs]
        rng = np.random.default_rng(1)
        for _ in range(60):
            obs, r, te, tr, _ = env.step(int(rng.integers(10)))
            out.append(obs.copy())
            out.append(np.array([r]))
            if te or tr:
                break
        return out

    a, b, c = rollout(5), rollout(5), rollout(6)
    assert len(a) == len(b) and all((x == y).all() for x, y in zip(a, b, strict=True))
    assert len(a) != len(c) or any((x != y).any() for x, y in zip(a, c, strict=True))


def test_progress_reward_is_distance_decrease(phantom):
    env = make(phantom, branch_noise_deg=0.0)
    env.place(int(phantom.tree.correct_path[30]), 0.0)
    d0 = env.state.last_on_path_distance
    _, r, *_, info = env.step(FORWARD)
    assert info["on_path"]
    assert r == pytest.approx(d0 - info["distance"]) and r > 2


def test_wrong_branch_minus_20_and_back_plus_20(phantom):
    env = make(phantom, branch_noise_deg=0.0, carina_margin_deg=0.0, translation_px=3.0)
    b1 = phantom.bifurcations_on_path()[0]
    wrong = phantom.tree.child_angle[b1][[not phantom.tree.on_path[c] for c in phantom.tree.children[b1]]][0]
    roll = 0.0 if wrong > 0 else math.pi  # bend the tip towards the wrong child
    env.place(b1, roll)
    _, r, term, _, info = env.step(FORWARD)
    assert not info["on_path"] and info["reward_terms"]["branch"] == -20 and not term
    assert r == pytest.approx(-20)
    _, r, _, _, info = env.step(BACKWARD)
    assert info["on_path"] and info["reward_terms"]["branch"] == 20
    # the progress term telescopes: the detour earns nothing in total
    assert info["reward_terms"]["progress"] == pytest.approx(0.0)


def test_leaving_the_model_minus_50_terminates(phantom):
    env = make(phantom)
    outlet = int(np.flatnonzero(phantom.tree.outlet)[0])
    env.place(outlet, 0.0)
    _, r, term, trunc, info = env.step(FORWARD)
    assert info["reward_terms"]["exit"] == -50 and term and not trunc and info["outcome"] == "exit"
    env2 = make(phantom, exit_terminates=False)
    env2.place(outlet, 0.0)
    _, r2, term2, *_ = env2.step(FORWARD)
    assert r2 == pytest.approx(-50) and not term2


def test_torque_over_threshold_minus_100_terminates(phantom):
    env = make(phantom)
    t = phantom.tree
    dead_end = next(
        v
        for v in range(len(phantom.nodes))
        if not t.children[v] and not t.outlet[v] and v != phantom.target_node and not t.on_path[v]
    )
    env.place(dead_end, 0.0)
    torques, rewards = [], []
    for _ in range(10):
        _, r, term, _, info = env.step(FORWARD)
        torques.append(info["torque"])
        rewards.append(r)
        if term:
            break
    assert term and info["outcome"] == "torque" and info["reward_terms"]["torque"] == -100
    assert all(a < b for a, b in zip(torques[:-1], torques[1:], strict=False))  # pushing builds torque
    assert torques[-1] > env.params.torque_limit >= max(torques[:-1])
    assert len(torques) >= 2  # one push is not enough to exceed the limit


def test_success_within_5_px(phantom):
    env = make(phantom, translation_px=1.0)
    gx, gy = phantom.target
    start = phantom.target_node
    while math.dist(phantom.nodes[start], (gx, gy)) < 10:
        start = int(phantom.tree.parent[start])
    env.place(start, 0.0)
    seen = []
    for _ in range(20):
        _, _, term, _, info = env.step(FORWARD)
        d = math.dist(info["tip"], (gx, gy))
        seen.append(d)
        assert info["success"] == (d <= 5.0) and term == info["success"]
        if term:
            break
    assert info["outcome"] == "success" and max(seen) > 5.0


def test_truncation_at_200_steps(phantom):
    env = make(phantom)
    for t in range(1, 201):
        _, _, term, trunc, info = env.step(FORWARD if t % 2 else BACKWARD)
        assert not term
        assert trunc == (t == 200)
    assert info["outcome"] == "truncated"


def test_rotation_acts_only_while_translating(phantom):
    env = make(phantom, backlash_deg=0.0, backlash_per_100px_deg=0.0, backlash_per_rad_deg=0.0)
    env.place(int(phantom.tree.correct_path[2]), 0.3)  # at the minimum insertion: cannot retract
    env.state.tip = int(phantom.tree.correct_path[1])
    before = env.state.tip_roll
    env.step(action_index(-1, 2))  # backward + fast CW, but the wire cannot move back
    assert env.state.tip_roll == pytest.approx(before)
    env.step(action_index(1, 2))  # forward + fast CW: the full rotation
    assert env.state.tip_roll == pytest.approx(before + math.radians(env.params.fast_rotation_deg))


def test_backlash_grows_with_insertion_and_curvature(phantom):
    from casog.sim.physics import backlash

    env = make(phantom)
    path = phantom.tree.correct_path
    bands = [backlash(env.params, phantom.tree, int(n)) for n in path[::10]]
    assert all(a <= b for a, b in zip(bands[:-1], bands[1:], strict=False)) and bands[-1] > 2 * bands[0]


def test_mirrored_roll_is_ambiguous(phantom):
    """Two states with identical observations (roll φ and its mirror −φ) where the same action
    sends the tip into different branches: the paper's partial-observability figure."""
    kw = dict(
        branch_noise_deg=0.0,
        carina_margin_deg=0.0,
        translation_px=4.0,
        backlash_deg=0.0,
        backlash_per_100px_deg=0.0,
        backlash_per_rad_deg=0.0,
    )
    triple = phantom.bifurcations_on_path()[-1]
    start = nodes_before(phantom, triple, 3)
    phi = math.radians(60)
    env_a, env_b = make(phantom, **kw), make(phantom, **kw)
    obs_a, obs_b = env_a.place(start, phi), env_b.place(start, -phi)
    assert (obs_a == obs_b).all()
    assert deflection(env_a.params, phi) == pytest.approx(deflection(env_a.params, -phi))
    action = action_index(1, 2)  # forward + fast CW
    env_a.step(action)
    env_b.step(action)
    branch = {}
    for name, env in (("a", env_a), ("b", env_b)):
        node = env.state.tip
        while int(phantom.tree.parent[node]) != triple:
            node = int(phantom.tree.parent[node])
        branch[name] = node
    assert branch["a"] != branch["b"]


def test_shaft_follows_the_leader(phantom):
    env = make(phantom, branch_noise_deg=0.0, translation_px=3.0)
    obs0 = env.place(int(phantom.tree.correct_path[20]), 0.0)
    env.step(FORWARD)
    obs1, *_ = env.step(FORWARD)
    assert obs1[1].sum() > obs0[1].sum()
    env.step(BACKWARD)
    obs2, *_ = env.step(BACKWARD)
    # retracting walks back along the path the tip traced: the same wire image as before
    assert (obs2[1] == obs0[1]).all()


def test_camera_preprocessing_iou_over_an_episode(phantom):
    from casog.demos.volunteers import VOLUNTEERS, VolunteerPolicy

    env = GuidewireDeliveryEnv(phantom, render_mode="rgb_array")
    obs, _ = env.reset(seed=11)
    policy = VolunteerPolicy(VOLUNTEERS[0], phantom, env.params, np.random.default_rng(0))
    vessel_iou, wire_iou = [], []
    for _ in range(200):
        frame = env.render()
        assert frame.shape == (140, 140, 3) and frame.dtype == np.uint8
        v, w = preprocess(frame)
        vessel_iou.append(iou(v, obs[0]))
        wire_iou.append(iou(w, obs[1]))
        obs, _, term, trunc, _ = env.step(policy.act(obs))
        if term or trunc:
            break
    assert min(vessel_iou) >= 0.97
    assert min(wire_iou) >= 0.9
    big = env.render_frame(scale=3)
    assert big.shape == (420, 420, 3)
    v, w = preprocess(big)
    assert iou(v, obs[0]) >= 0.95


def test_preprocess_rejects_bad_frames():
    with pytest.raises(ValueError):
        preprocess(np.zeros((140, 140), dtype=np.uint8))


def test_phantom_json_round_trip(phantom, tmp_path):
    path = phantom.save(tmp_path)
    back = Phantom.load(path)
    assert back.id == phantom.id and (back.vessel_mask == phantom.vessel_mask).all()
    assert np.allclose(back.nodes, phantom.nodes, atol=1e-3) and back.target_node == phantom.target_node
    assert back.correct_path_length == pytest.approx(phantom.correct_path_length, abs=1e-2)


def test_default_phantom_layout(phantom):
    t = phantom.tree
    assert 130 <= phantom.correct_path_length <= 142  # the issue: roughly 130-140 px
    bifs = phantom.bifurcations_on_path()
    assert len(bifs) >= 4
    triple = [b for b in bifs if len(t.children[b]) == 3]
    assert len(triple) == 1
    assert 0.75 <= t.depth[triple[0]] / phantom.correct_path_length <= 0.9  # about five sixths
    leaves = [v for v in range(len(phantom.nodes)) if not t.children[v] and v != phantom.outset_node]
    assert any(t.outlet[v] for v in leaves) and any(not t.outlet[v] for v in leaves)
    widths = 2 * phantom.radius
    assert widths.min() >= 3 and widths.max() <= 5


def test_near_bifurcation_is_within_radius_of_a_path_bifurcation(phantom):
    b = phantom.nodes[phantom.bifurcations_on_path()[0]]
    points = np.array([b, b + (3.0, 3.9), b + (3.0, 4.1), phantom.nodes[phantom.outset_node]])
    # distances 0, 4.92, 5.08, and the outset (far from every bifurcation)
    assert phantom.near_bifurcation(points, 5.0).tolist() == [True, True, False, False]
    assert phantom.near_bifurcation(points, 0.5).tolist() == [True, False, False, False]
    assert phantom.near_bifurcation(np.zeros((0, 2)), 6.0).shape == (0,)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_generated_phantoms_run(seed):
    ph = Phantom.generate(seed)
    assert ph.to_json() == Phantom.generate(seed).to_json()
    assert len(ph.bifurcations_on_path()) >= 3
    env = gym.make(ENV_ID, phantom=ph)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (2, 140, 140)
    for _ in range(30):
        env.step(FORWARD)


def _draw_mask(tmp_path, with_island=False):
    img = np.zeros((140, 140), np.uint8)
    cv2.line(img, (70, 139), (70, 80), 255, 4)
    cv2.line(img, (70, 80), (40, 40), 255, 3)
    cv2.line(img, (70, 80), (105, 45), 255, 3)
    if with_island:
        cv2.circle(img, (20, 120), 5, 255, -1)
    path = tmp_path / "lab_mask.png"
    cv2.imwrite(str(path), img)
    return path


def test_phantom_from_mask(tmp_path):
    path = _draw_mask(tmp_path)
    ph = Phantom.from_mask(path, outset=(70, 138), target=(45, 46))
    assert len(ph.bifurcations_on_path()) >= 1
    assert 80 <= ph.correct_path_length <= 110
    env = gym.make(ENV_ID, phantom=ph)
    env.reset(seed=0)
    for _ in range(10):
        env.step(FORWARD)
    back = Phantom.load(ph.save(tmp_path / "ph"))
    assert (back.vessel_mask == ph.vessel_mask).all()


def test_phantom_from_mask_errors(tmp_path):
    path = _draw_mask(tmp_path, with_island=True)
    with pytest.raises(PhantomError, match="outset .* not inside a vessel"):
        Phantom.from_mask(path, outset=(5, 5), target=(45, 46))
    with pytest.raises(PhantomError, match="target .* not inside a vessel"):
        Phantom.from_mask(path, outset=(70, 138), target=(130, 130))
    with pytest.raises(PhantomError, match="not connected"):
        Phantom.from_mask(path, outset=(70, 138), target=(20, 120))
    with pytest.raises(PhantomError, match="not a readable image"):
        Phantom.from_mask(tmp_path / "missing.png", outset=(1, 1), target=(2, 2))
