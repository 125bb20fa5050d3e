"""One reward rule: the env's per-step rewards are what ``casog.sim.physics.track_rewards`` gives for the
same tip track (the service scores robot deliveries with it), term by term situations included."""

from __future__ import annotations

import math

import numpy as np
import pytest

from casog.sim import GuidewireDeliveryEnv, Phantom
from casog.sim.actions import action_index
from casog.sim.physics import track_rewards

FORWARD, BACKWARD = action_index(1, 0), action_index(-1, 0)


@pytest.fixture(scope="module")
def phantom() -> Phantom:
    return Phantom.default()


def wrong_child(phantom: Phantom, node: int) -> int:
    tree = phantom.tree
    return next(c for c in tree.children[node] if not tree.on_path[c])


def up(phantom: Phantom, node: int, k: int) -> int:
    for _ in range(k):
        node = int(phantom.tree.parent[node])
    return node


def down(phantom: Phantom, node: int, k: int) -> int:
    for _ in range(k):
        node = phantom.tree.children[node][0]
    return node


def run(env: GuidewireDeliveryEnv, actions) -> dict:
    """The env's rewards and reward terms over ``actions`` from its current state, with the tip track
    (T, 2), torque (T,) and on_path (T,) a bridge would report; stops where the episode ends."""
    s = env.state
    out = {"tip": [tuple(env.phantom.nodes[s.tip])], "torque": [0.0], "on_path": [bool(env.tree.on_path[s.tip])],
           "rewards": [], "terms": [], "outcome": ""}
    for a in actions:
        _, r, term, trunc, info = env.step(int(a))
        out["tip"].append(info["tip"])
        out["torque"].append(info["torque"])
        out["on_path"].append(info["on_path"])
        out["rewards"].append(r)
        out["terms"].append(info["reward_terms"])
        out["outcome"] = info["outcome"]
        if term or trunc:
            break
    return out


def assert_track_gives_env_rewards(phantom: Phantom, ep: dict) -> None:
    tip = np.asarray(ep["tip"], dtype=np.float32)
    torque = np.asarray(ep["torque"], dtype=np.float32)
    rewards, on_path = track_rewards(phantom, tip, torque, ep["outcome"])
    assert rewards.shape == (len(ep["rewards"]),)
    np.testing.assert_allclose(rewards, ep["rewards"], atol=1e-4)
    assert on_path.tolist() == ep["on_path"]


def situation(phantom: Phantom, name: str) -> tuple[GuidewireDeliveryEnv, list[int]]:
    """A constructed start and the actions from it; each reaches the reward term it is named for."""
    tree = phantom.tree
    b1 = phantom.bifurcations_on_path()[0]
    env = GuidewireDeliveryEnv(phantom, branch_noise_deg=0.0, carina_margin_deg=0.0, translation_px=3.0)
    env.reset(seed=0)
    if name == "detour":  # into the wrong branch at the first bifurcation (−20), back (+20), on again
        angle = tree.child_angle[b1][[not tree.on_path[c] for c in tree.children[b1]]][0]
        env.place(up(phantom, b1, 4), 0.0 if angle > 0 else math.pi)  # the tip bent towards the wrong child
        return env, [FORWARD, FORWARD, FORWARD, BACKWARD, BACKWARD, BACKWARD, BACKWARD]
    if name == "starts_off_path":  # progress measured from where the tip left the path
        env.place(down(phantom, wrong_child(phantom, b1), 8), 0.0)
        return env, [BACKWARD] * 5
    if name == "exit":
        env.place(up(phantom, int(np.flatnonzero(tree.outlet)[0]), 7), 0.0)
        return env, [FORWARD] * 5
    if name == "torque":
        dead_end = next(v for v in range(len(phantom.nodes))
                        if not tree.children[v] and not tree.outlet[v] and v != phantom.target_node
                        and not tree.on_path[v])
        env.place(up(phantom, dead_end, 4), 0.0)
        return env, [FORWARD] * 12
    raise ValueError(name)


@pytest.mark.parametrize(("name", "term", "value"), [
    ("detour", "branch", -20.0), ("starts_off_path", "branch", 20.0), ("exit", "exit", -50.0),
    ("torque", "torque", -100.0),
])
def test_track_rewards_equal_the_envs_in_each_situation(phantom: Phantom, name: str, term: str,
                                                        value: float) -> None:
    env, actions = situation(phantom, name)
    ep = run(env, actions)
    assert value in [t[term] for t in ep["terms"]]  # the episode reaches the term it is about
    if name in ("detour", "starts_off_path"):  # and the progress telescoping across the detour
        assert any(t["progress"] != 0 for t in ep["terms"]) and any(not on for on in ep["on_path"])
    if name == "detour":
        assert 20.0 in [t["branch"] for t in ep["terms"]]
    assert_track_gives_env_rewards(phantom, ep)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_track_rewards_equal_the_envs_on_random_episodes(phantom: Phantom, seed: int) -> None:
    env = GuidewireDeliveryEnv(phantom)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    ep = run(env, rng.choice(10, size=80, p=[0.3] + [0.1] * 5 + [0.05] * 4))
    assert len(ep["rewards"]) >= 5
    assert_track_gives_env_rewards(phantom, ep)
