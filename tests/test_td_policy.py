"""π and the greedy action in the TD pass (issue 11, item 1): the same distribution the policy object
serves, for every algorithm (BC too, which has no TD errors), and the per-episode report the worker stores."""

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from casog.train import load_policy, make_config, train
from casog.train.td import episode_report, td_and_policy, td_errors
from casog.train.toy import toy_transitions

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def toy():
    return toy_transitions(n_episodes=4, steps=12, seed=3)


def _raw_observations(t):
    """The transitions' o_t and o_{t−1} as the robot sends them: (N, 2, H, W) [vessel, wire] masks."""
    h, w = t.image_shape
    unpack = lambda packed: np.unpackbits(packed, axis=-1)[..., : h * w].reshape(-1, h, w)  # noqa: E731
    vessel = unpack(t.vessels[t.phantom])
    return np.stack([vessel, unpack(t.frames[t.frame])], 1), np.stack([vessel, unpack(t.frames[t.prev_frame])], 1)


@pytest.mark.parametrize("algo", ["casog", "bc", "cql", "bcq"])
def test_pi_is_what_the_policy_serves(algo, toy, tmp_path):
    train(make_config(algo, "smoke"), toy, tmp_path, progress=False)
    r = td_and_policy(tmp_path, toy, device="cpu", batch_size=7)  # batches that do not divide N
    assert r.probs.shape == (len(toy), 10) and r.greedy.shape == (len(toy),)
    np.testing.assert_allclose(r.probs.sum(1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(r.greedy, r.probs.argmax(1))
    obs, prev = _raw_observations(toy)
    actions, probs = load_policy(tmp_path).act_batch(obs, prev, toy.prev_action)
    np.testing.assert_allclose(r.probs, probs, atol=1e-5)
    np.testing.assert_array_equal(r.greedy, actions)
    if algo == "bc":
        assert r.td is None
        with pytest.raises(ValueError, match="no Q-function"):
            td_errors(tmp_path, toy)
    else:
        np.testing.assert_allclose(r.td, td_errors(tmp_path, toy, device="cpu"), rtol=1e-5)


def test_episode_report_and_cli_json(tmp_path):
    from casog.cli import app
    from casog.data.dataset import write_dataset
    from casog.demos.generate import volunteer_episodes
    from casog.demos.volunteers import VOLUNTEERS
    from casog.sim.phantom import Phantom

    data = tmp_path / "data"
    ph = Phantom.default()
    write_dataset(data, volunteer_episodes(0, ph, volunteers=VOLUNTEERS[:1], deliveries=2), [ph])
    model = tmp_path / "model"
    r = CliRunner().invoke(app, ["train", "--algo", "casog", "--preset", "smoke", "--data", str(data),
                                 "--out", str(model), "--set", "rl_steps=4", "--quiet"])
    assert r.exit_code == 0, r.output
    out = tmp_path / "td.json"
    r = CliRunner().invoke(app, ["td", "--model", str(model), "--data", str(data), "--json", str(out)])
    assert r.exit_code == 0, r.output
    report = json.loads(out.read_text())
    assert report == json.loads(json.dumps(episode_report(model, data, device="cpu")))
    files = sorted(p.name for p in data.glob("*.npz"))
    assert sorted(report["episodes"]) == sorted(report["policy"]) == files
    for name in files:
        with np.load(data / name) as z:
            n = int(z["actions"].shape[0])
        pi = report["policy"][name]
        assert len(report["episodes"][name]) == len(pi["greedy"]) == len(pi["probs"]) == n
        assert all(len(p) == 10 and abs(sum(p) - 1) < 1e-4 for p in pi["probs"])
        assert pi["greedy"] == [int(np.argmax(p)) for p in pi["probs"]]
    r = CliRunner().invoke(app, ["td", "--model", str(model), "--data", str(data)])
    assert r.exit_code == 0 and "greedy action = recorded action at" in r.output
