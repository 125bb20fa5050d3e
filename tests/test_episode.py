"""Episode format round trip, each malformed-file error, atomic writes, transitions, dataset statistics."""

from __future__ import annotations

import json

import numpy as np
import pytest

from casog.data import EpisodeFormatError, Transitions, load_dataset, load_episode, save_episode
from casog.data.episode import Episode, check_episode, episode_bytes
from casog.data.stats import volunteer_table
from casog.demos.generate import generate_dataset, volunteer_episodes
from casog.sim.actions import START_ACTION


def small_episode(t: int = 5, terminated: bool = True) -> Episode:
    rng = np.random.default_rng(0)
    return Episode(
        wire=rng.random((t + 1, 140, 140)) < 0.05,
        actions=rng.integers(0, 10, t),
        rewards=rng.normal(size=t).astype(np.float32),
        tip=rng.uniform(0, 139, (t + 1, 2)).astype(np.float32),
        torque=rng.uniform(0, 1, t + 1).astype(np.float32),
        on_path=rng.random(t + 1) < 0.5,
        terminated=terminated,
        truncated=not terminated,
        meta={
            "operator_id": "V1",
            "phantom_id": "default",
            "outcome": "success" if terminated else "truncated",
        },
    )


def test_round_trip(tmp_path):
    ep = small_episode()
    path = save_episode(ep, tmp_path / "e.npz")
    back = load_episode(path)
    assert (back.wire == ep.wire).all() and (back.actions == ep.actions).all()
    assert np.allclose(back.rewards, ep.rewards) and np.allclose(back.tip, ep.tip)
    assert back.meta == ep.meta and back.terminated and not back.truncated
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left behind


def test_wire_masks_are_bit_packed(tmp_path):
    ep = small_episode(t=50)
    with np.load(save_episode(ep, tmp_path / "e.npz")) as z:
        assert z["wire_packed"].dtype == np.uint8 and z["wire_packed"].shape == (51, 140 * 140 // 8)


def write_arrays(tmp_path, **changes) -> object:
    arrays = small_episode().to_arrays()
    for k, v in changes.items():
        if v is None:
            arrays.pop(k)
        else:
            arrays[k] = v
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize(
    "field, value, problem",
    [
        ("actions", None, "missing"),
        ("actions", np.array([0, 1, 2, 3, 11], dtype=np.int8), "values must lie"),
        ("actions", np.array([0.0, 1, 2, 3, 4]), "dtype"),
        ("rewards", np.array([0, 1, np.nan, 0, 0], dtype=np.float32), "NaN"),
        ("rewards", np.zeros(4, dtype=np.float32), "expected shape"),
        ("wire_packed", np.zeros((6, 10), dtype=np.uint8), "expected uint8"),
        ("tip", np.full((6, 2), 500.0, dtype=np.float32), "inside"),
        ("torque", -np.ones(6, dtype=np.float32), "non-negative"),
        ("torque", np.full(6, 1e39), "NaN or infinity"),  # finite as float64, infinite as stored (float32)
        ("meta", np.frombuffer(b"{not json", dtype=np.uint8), "not valid JSON"),
        ("meta", np.frombuffer(json.dumps({"operator_id": "V1"}).encode(), dtype=np.uint8), "missing"),
        ("format_version", np.array(99), "unsupported version"),
    ],
)
def test_malformed_fields_are_named(tmp_path, field, value, problem):
    path = write_arrays(tmp_path, **{field: value})
    with pytest.raises(EpisodeFormatError, match=problem) as err:
        load_episode(path)
    assert err.value.field.startswith(field) and str(path) in str(err.value)


def test_an_episode_in_memory_passes_the_rules_a_file_does(tmp_path):
    """``check_episode`` gives what loading the episode's file gives; a rule broken names the field."""
    ep = small_episode()
    ep.rewards, ep.meta["pair"] = ep.rewards.astype(np.float64), (1, 2)
    checked, back = check_episode(ep, "e.npz"), load_episode(save_episode(ep, tmp_path / "e.npz"))
    for name in ("wire", "actions", "rewards", "tip", "torque", "on_path"):
        a, b = getattr(checked, name), getattr(back, name)
        assert a.dtype == b.dtype and (a == b).all(), name
    assert checked.meta == back.meta and checked.meta["pair"] == [1, 2]
    assert episode_bytes(checked) == episode_bytes(ep) == (tmp_path / "e.npz").read_bytes()
    ep.actions = ep.actions.copy()
    ep.actions[0] = 10
    with pytest.raises(EpisodeFormatError, match="values must lie") as err:
        check_episode(ep, "e.npz")
    assert err.value.field == "actions" and err.value.path == "e.npz"


def test_unknown_outcome(tmp_path):
    meta = {"operator_id": "V1", "phantom_id": "default", "outcome": "great"}
    path = write_arrays(tmp_path, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8))
    with pytest.raises(EpisodeFormatError, match="meta.outcome"):
        load_episode(path)


def test_not_an_archive_and_pickles_refused(tmp_path):
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"definitely not a zip")
    with pytest.raises(EpisodeFormatError, match="not a readable"):
        load_episode(junk)
    path = write_arrays(tmp_path, meta=np.array([{"evil": 1}], dtype=object))
    with pytest.raises(EpisodeFormatError, match="meta"):
        load_episode(path)


def test_atomic_write_keeps_old_file_on_failure(tmp_path, monkeypatch):
    path = save_episode(small_episode(), tmp_path / "e.npz")
    before = path.read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez_compressed", boom)
    with pytest.raises(OSError):
        save_episode(small_episode(t=7), path)
    assert path.read_bytes() == before and list(tmp_path.iterdir()) == [path]


def test_transitions_start_token_and_done():
    eps = [small_episode(4, terminated=True), small_episode(3, terminated=False)]
    from casog.sim.phantom import Phantom

    tr = Transitions.from_episodes(eps, {"default": Phantom.default()})
    assert len(tr) == 7 and tr.frames.shape == (5 + 4, 140 * 140 // 8)
    assert tr.prev_action[0] == START_ACTION and tr.prev_frame[0] == tr.frame[0]  # o_0 = o_1
    assert tr.prev_action[1] == eps[0].actions[0] and tr.prev_frame[1] == tr.frame[0]
    assert (tr.next_frame == tr.frame + 1).all()
    assert tr.done.tolist() == [False, False, False, True, False, False, False]  # truncation bootstraps
    assert tr.prev_action[4] == START_ACTION and tr.frame[4] == 5
    unpacked = np.unpackbits(tr.frames[tr.frame[5]])[: 140 * 140].reshape(140, 140)
    assert (unpacked == eps[1].wire[1]).all()
    train, valid = tr.split(0.5, seed=0)
    assert len(train) + len(valid) == len(tr) and set(train.episode).isdisjoint(set(valid.episode))


def test_default_dataset_matches_the_paper(tmp_path):
    """The paper: 39/42 successes, 13.05 mean backward steps, 123.90 mean reward, 2476 steps."""
    paths = generate_dataset(tmp_path, seed=0)
    assert len(paths) == 42
    ds = load_dataset(tmp_path)
    rows = volunteer_table(ds.episodes)
    mean = rows[-1]
    assert len(rows) == 8 and all(r.episodes == 6 for r in rows[:-1])
    assert 36 <= mean.successes <= 42
    assert 10 <= mean.mean_backward_steps <= 16
    assert 116 <= mean.mean_episode_reward <= 132
    assert 0.8 * 2476 <= mean.steps <= 1.2 * 2476
    # rotation habits differ visibly: someone never uses fast rotation, someone prefers it
    fast = [r.mean_fast_rotations for r in rows[:-1]]
    slow = [r.mean_slow_rotations for r in rows[:-1]]
    assert min(fast) < 0.5 and max(fast) > 5
    assert any(f > s for f, s in zip(fast, slow, strict=True)) and any(
        s > 3 * f + 5 for f, s in zip(fast, slow, strict=True)
    )


def test_volunteers_never_read_the_hidden_roll():
    """Same observations and same volunteer randomness -> same actions, whatever the hidden roll."""
    import casog.demos.volunteers as v

    src = open(v.__file__).read()
    assert "tip_roll" not in src and "motor_roll" not in src and ".state" not in src
    eps_a = volunteer_episodes(seed=3, deliveries=1)
    eps_b = volunteer_episodes(seed=3, deliveries=1)
    assert all((a.actions == b.actions).all() for a, b in zip(eps_a, eps_b, strict=True))


def test_split_of_a_subset_holds_out_a_fifth_of_the_present_episodes():
    from casog.sim.phantom import Phantom

    eps = [small_episode(3, terminated=bool(i % 2)) for i in range(12)]
    tr = Transitions.from_episodes(eps, {"default": Phantom.default()})
    assert tr.episode_success.tolist() == [bool(i % 2) for i in range(12)]
    ok = tr.select_episodes(np.flatnonzero(tr.episode_success))  # ids 1, 3, ..., 11
    train, valid = ok.split(0.2, seed=0)
    assert len(set(valid.episode)) == 1 and len(set(train.episode)) == 5
    assert set(train.episode) | set(valid.episode) == {1, 3, 5, 7, 9, 11}
