"""The evaluation protocol on policies whose outcome is known, and the Human row on hand-made episodes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from casog.data.episode import Episode
from casog.evaluate import evaluate, format_results, human_row, results_csv, simulate_deliveries, table_row
from casog.sim.actions import action_index


def always(a):
    return lambda obs, prev_obs, prev_action: np.full(len(obs), a)


def test_always_forward_fails_at_the_triple_bifurcation():
    deliveries = simulate_deliveries(always(action_index(1, 0)), n=6, seed=0)
    assert len(deliveries) == 6
    assert all(d.backward_steps == 0 for d in deliveries)
    assert all(d.outcome in {"success", "torque", "exit", "truncated"} for d in deliveries)
    assert not all(d.success for d in deliveries)


def test_always_backward_truncates_and_is_reproducible():
    res = evaluate(always(action_index(-1, 0)), n=4, seeds=(0, 1))
    assert [r.success_rate for r in res] == [0.0, 0.0]
    assert all(d.outcome == "truncated" and d.steps == 200 for r in res for d in r.deliveries)
    assert math.isnan(res[0].backward_mean)
    again = evaluate(always(action_index(-1, 0)), n=4, seeds=(0, 1))
    assert [d.reward for d in res[0].deliveries] == [d.reward for d in again[0].deliveries]


def test_first_step_gets_no_previous_observation():
    calls = []

    def policy(obs, prev_obs, prev_action):
        calls.append((prev_obs is None, prev_action is None))
        return np.full(len(obs), action_index(-1, 0))

    simulate_deliveries(policy, n=2, seed=0)
    assert calls[0] == (True, True) and all(c == (False, False) for c in calls[1:])


def _ep(actions, success, reward):
    t = len(actions)
    r = np.zeros(t, dtype=np.float32)
    r[-1] = reward
    return Episode(np.zeros((t + 1, 4, 4), bool), np.asarray(actions), r, np.zeros((t + 1, 2), np.float32),
                   np.zeros(t + 1, np.float32), np.ones(t + 1, bool), True, False,
                   {"operator_id": "V", "phantom_id": "p", "outcome": "success" if success else "torque"})


def test_human_row_hand_computed():
    b, f = action_index(-1, 0), action_index(1, 0)
    eps = [_ep([f, b, b, f], True, 120.0), _ep([f, b, f, b, b, b], True, 130.0), _ep([b, f], False, -50.0)]
    row = human_row(eps)
    assert row.success[0] == pytest.approx(2 / 3)
    assert row.backward_mean[0] == pytest.approx(3.0)  # (2 + 4) / 2, failures excluded
    assert row.backward_std[0] == pytest.approx(1.0)
    assert row.reward_mean[0] == pytest.approx(200 / 3)
    text = format_results([row])
    assert "66.67%" in text and "| Human |" in text
    assert results_csv([row]).splitlines()[1].startswith("Human,0.666667")


def test_table_row_mean_and_std_over_seeds():
    res = evaluate(always(action_index(-1, 0)), n=2, seeds=(0, 1, 2))
    row = table_row("back", res, hours=[1.0, 2.0, 3.0])
    assert row.seeds == 3 and row.success == (0.0, 0.0)
    assert row.hours[0] == pytest.approx(2.0) and row.hours[1] == pytest.approx(np.std([1, 2, 3]))


def test_eval_report_is_one_json_schema_that_round_trips():
    """``casog eval --json``, reproduce's results/ and the service's evaluation rows share EvalReport."""
    import json

    from casog.evaluate import EvalReport

    res = evaluate(always(action_index(-1, 0)), n=2, seeds=(0, 1))  # never succeeds: no backward-steps figure
    report = EvalReport.of(res)
    row = table_row("back", res)
    assert (report.n_episodes, report.seeds, report.success_rate) == (4, [0, 1], row.success[0])
    assert report.backward_steps_mean is None and report.episode_reward_mean == pytest.approx(row.reward_mean[0])
    assert sum(report.outcomes.values()) == 4 and report.torque_stop_rate == report.outcomes.get("torque", 0) / 4
    text = report.to_json()
    assert "NaN" not in text  # PostgreSQL's JSON refuses NaN
    d = json.loads(text)
    assert "training_hours" not in d  # unknown here; the service adds its own
    assert {"n_episodes", "seeds", "success_rate", "backward_steps_mean", "backward_steps_std", "episode_reward_mean",
            "episode_reward_std", "torque_stop_rate"} <= set(d)  # what the service's evaluation row reads
    back = EvalReport.from_dict(d)
    assert back.to_dict() == d and [len(r.deliveries) for r in back.per_seed] == [2, 2]
    assert table_row("back", back.per_seed) == row  # the per-seed results give the same table row
    timed = EvalReport.from_dict(json.loads(EvalReport.of(res[:1], training_hours=0.5).to_json()))
    assert timed.training_hours == 0.5 and timed.per_seed[0].deliveries == res[0].deliveries


def test_eval_report_says_how_the_actions_were_chosen():
    """``selection``: greedy unless the deliveries drew from π; a report from before the field is greedy."""
    import json

    from casog.evaluate import EvalReport

    res = evaluate(always(action_index(-1, 0)), n=1, seeds=(0,))
    d = json.loads(EvalReport.of(res, selection="sampled").to_json())
    assert d["selection"] == "sampled" and EvalReport.from_dict(d).selection == "sampled"
    del d["selection"]
    assert EvalReport.from_dict(d).selection == "greedy"
    with pytest.raises(ValueError, match="selection"):
        EvalReport.of(res, selection="argmax")
