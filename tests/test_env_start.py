"""The env started at a stored state (``reset(options={"start_actions": ...})``) is the state a replay
reaches: the same observation, tip, torque, and the same delivery from there on; only the step count
restarts."""

from __future__ import annotations

import numpy as np
import pytest

from casog.demos.generate import record_episode, volunteer_episodes
from casog.demos.volunteers import VOLUNTEERS
from casog.sim.env import GuidewireDeliveryEnv

ACTIONS = [0, 0, 1, 0, 2, 0, 0, 3, 0, 5, 0, 0, 4, 0, 0, 0, 1, 0, 0, 6, 0, 0]


def replayed(seed: int, actions: list[int]):
    env = GuidewireDeliveryEnv()
    obs, info = env.reset(seed=seed)
    for a in actions:
        obs, _, terminated, truncated, info = env.step(a)
        assert not (terminated or truncated)
    return env, obs, info


@pytest.mark.parametrize("t", [0, 1, 9, len(ACTIONS) - 3])
def test_start_equals_the_replayed_state(t: int) -> None:
    ref, ref_obs, ref_info = replayed(11, ACTIONS[:t])
    env = GuidewireDeliveryEnv()
    obs, info = env.reset(seed=11, options={"start_actions": ACTIONS[:t]})
    np.testing.assert_array_equal(obs, ref_obs)
    assert info["tip"] == ref_info["tip"] and info["tip_node"] == ref_info["tip_node"]
    assert info["roll"] == ref_info["roll"] and info["motor_roll"] == ref_info["motor_roll"]
    assert info["torque"] == (ref_info["torque"] if t else 0.0)
    assert info["step"] == 0 and info["reward_terms"] == {} and info["outcome"] == ""
    # the hidden state and the random stream go on as the replay's: the same delivery from here
    for a in ACTIONS[t:]:
        o1, r1, te1, tr1, i1 = ref.step(a)
        o2, r2, te2, tr2, i2 = env.step(a)
        np.testing.assert_array_equal(o1, o2)
        assert (r1, te1, tr1, i1["tip"], i1["torque"]) == (r2, te2, tr2, i2["tip"], i2["torque"])
    assert env.state.steps == len(ACTIONS) - t  # its own step count


def test_a_volunteer_episode_restarts_at_any_step() -> None:
    ep = volunteer_episodes(seed=3, volunteers=VOLUNTEERS[:1], deliveries=1)[0]
    env = GuidewireDeliveryEnv()
    for t in (0, ep.length // 2, ep.length - 1):
        obs, info = env.reset(seed=ep.meta["seed"], options={"start_actions": ep.actions[:t]})
        np.testing.assert_array_equal(obs[1].astype(bool), ep.wire[t])
        assert info["tip"] == pytest.approx(tuple(ep.tip[t]))
        assert info["torque"] == pytest.approx(float(ep.torque[t]))
    # recorded from there with the rest of its actions, the episode is the stored one's tail
    rest = iter(ep.actions[t:])
    tail = record_episode(env, lambda _o: next(rest, None), ep.meta["seed"], {"operator_id": "x", "phantom_id": "default"},
                          options={"start_actions": ep.actions[:t]})
    np.testing.assert_array_equal(tail.wire, ep.wire[t:])
    np.testing.assert_allclose(tail.rewards, ep.rewards[t:])
    np.testing.assert_allclose(tail.torque, ep.torque[t:])
    assert tail.terminated == ep.terminated and tail.meta["outcome"] == ep.meta["outcome"]


def test_a_start_must_be_a_state_a_delivery_goes_on_from() -> None:
    env = GuidewireDeliveryEnv()
    with pytest.raises(ValueError, match=r"start_actions\[\d+\] ends the delivery \(torque\)"):
        env.reset(seed=0, options={"start_actions": [0] * 200})  # pushing on into a wall or a dead end
    with pytest.raises(ValueError, match=r"start_actions\[1\] = 10 is not an action"):
        env.reset(seed=0, options={"start_actions": [0, 10]})
    with pytest.raises(ValueError, match="not both"):
        env.reset(seed=0, options={"start_actions": [0], "tip_node": 3})
