"""Phantoms and targets at scale (issue 29): generated phantoms are valid for every seed, degenerate
geometry is refused, a delivery can be sent to another target, the target channel reaches the network,
and a policy trained with it beats one that cannot see it."""

import json

import numpy as np
import pytest
import torch

from casog.data.dataset import load_dataset
from casog.data.episode import EpisodeFormatError, check_episode
from casog.data.transitions import Transitions, episode_phantom
from casog.demos.generate import DATASET_INFO, generate_phantoms_dataset, volunteer_episodes
from casog.evaluate import EvalReport, evaluate, generated_phantoms
from casog.sim.env import GuidewireDeliveryEnv
from casog.sim.observation import TARGET_RADIUS_PX, target_mask
from casog.sim.phantom import MIN_PATH_PX, Phantom, PhantomError
from casog.sim.phantom_sets import (
    HELD_OUT_PHANTOM_SEEDS,
    RESERVED,
    VALIDATION_PHANTOM_SEEDS,
    parse_phantom_seeds,
    training_phantom_seeds,
)
from casog.train import load_policy, make_config, train
from casog.train.data import DeviceData
from casog.train.toy import target_right_actions, two_target_transitions

torch.set_num_threads(1)


def _valid(ph: Phantom) -> None:
    ph.check()
    assert len(ph.bifurcations_on_path()) >= 3
    assert 110 <= ph.correct_path_length <= 170
    assert ph.target_candidates(), ph.id  # somewhere else to go


@pytest.mark.parametrize("block", range(4))
def test_generated_phantoms_are_valid_for_every_seed(block):
    for seed in range(block * 15, block * 15 + 15):
        _valid(Phantom.generate(seed))


def test_the_reserved_phantoms_are_valid():
    """Thousands of seeds: ``bench/phantom_seeds.py`` (0.15 s of CPU each, too long for the suite)."""
    for seed in [*HELD_OUT_PHANTOM_SEEDS, *VALIDATION_PHANTOM_SEEDS]:
        _valid(Phantom.generate(seed))


def test_generate_is_deterministic_and_refuses_bad_seeds():
    a, b = Phantom.generate(7), Phantom.generate(7)
    np.testing.assert_array_equal(a.nodes, b.nodes)
    assert a.id == "generated-7"
    for bad in (-1, 1.5, "3", True):
        with pytest.raises(ValueError, match="non-negative integer"):
            Phantom.generate(bad)


def test_degenerate_geometry_is_refused():
    short = Phantom.from_polylines("short", [([(70.0, 139.5), (70.0, 130.0)], 2.4)], (70.0, 139.5), (70.0, 130.0))
    with pytest.raises(PhantomError, match=f"at least {MIN_PATH_PX:.0f} px"):
        short.check()
    one_node = Phantom.from_polylines("one", [([(70.0, 139.5), (70.0, 100.0)], 2.4)], (70.0, 139.5), (70.0, 139.5))
    with pytest.raises(PhantomError):
        one_node.check()
    # the simulator itself no longer indexes past a one-node correct path (it answered IndexError)
    env = GuidewireDeliveryEnv(one_node)
    obs, info = env.reset(seed=0)
    assert info["tip_node"] == one_node.outset_node


def test_with_target_moves_the_correct_path_the_reward_and_the_success():
    ph = Phantom.default()
    cands = ph.target_candidates()
    assert cands and all(ph.bifurcations_to(c) >= 2 for c in cands)
    other = min(cands, key=ph.bifurcations_to)  # the dead end right of the second bifurcation
    moved = ph.with_target(other)
    assert moved.id == ph.id and moved.target_node == other and ph.target_node != other
    assert moved.tree.on_path[other] and not ph.tree.on_path[other]
    assert moved.distance_map[round(moved.target[1]), round(moved.target[0])] == 0
    assert ph.with_target(ph.target) is ph  # the same point: the same phantom
    with pytest.raises(PhantomError, match="out of range"):
        ph.with_target(len(ph.nodes))
    # the volunteers, sent there, deliver there: each successful delivery ends within 5 px of it
    eps = volunteer_episodes(0, ph, deliveries=1, target=other)
    assert not ph.tree.on_path[other] and sum(e.success for e in eps) >= 6
    for e in eps:
        assert e.meta["target"] == pytest.approx(list(moved.target))
        if e.success:
            assert np.hypot(*(e.tip[-1] - moved.nodes[other])) <= 5.0


def test_target_observation_marks_the_target_on_the_roadmap():
    ph = Phantom.default()
    paper = GuidewireDeliveryEnv(ph)
    env = GuidewireDeliveryEnv(ph, observation="target")
    assert paper.observation_space.shape == (2, 140, 140) and env.observation_space.shape == (3, 140, 140)
    o_paper, _ = paper.reset(seed=3)
    obs, info = env.reset(seed=3)
    np.testing.assert_array_equal(obs[:2], o_paper)  # the paper's two channels are unchanged
    np.testing.assert_array_equal(obs[2], target_mask(ph.shape, ph.target))
    assert abs(int(obs[2].sum()) - np.pi * TARGET_RADIUS_PX**2) < 6  # a disc of radius 3 px: 28 ± a few
    other = ph.target_candidates()[0]
    obs, info = env.reset(seed=3, options={"target": other})
    assert info["target"] == pytest.approx(tuple(ph.nodes[other]))
    ys, xs = np.nonzero(obs[2])
    assert abs(xs.mean() - ph.nodes[other][0]) < 1 and abs(ys.mean() - ph.nodes[other][1]) < 1
    _, info = env.reset(seed=3)  # without the option: the phantom's own target again
    assert info["target"] == pytest.approx(ph.target)
    with pytest.raises(ValueError, match="observation"):
        GuidewireDeliveryEnv(ph, observation="rgb")


def test_episode_target_is_checked_and_defaults_to_the_phantoms():
    ph = Phantom.default()
    ep = volunteer_episodes(0, ph, deliveries=1)[0]
    assert "target" not in ep.meta and episode_phantom(ep, {ph.id: ph}) is ph  # old episodes keep working
    for bad in ([1.0], [1.0, float("nan")], "here", [True, 2]):
        ep.meta["target"] = bad
        with pytest.raises(EpisodeFormatError, match="meta.target"):
            check_episode(ep)


def test_transitions_and_device_data_carry_each_episodes_target():
    ph = Phantom.default()
    other = ph.target_candidates()[0]
    own = volunteer_episodes(0, ph, deliveries=1)[:2]
    sent = volunteer_episodes(1, ph, deliveries=1, target=other)[:2]
    t = Transitions.from_episodes(own + sent, {ph.id: ph})
    assert t.targets.shape[0] == 2
    first = t.goal[t.episode == 0][0]
    assert (t.goal[t.episode < 2] == first).all() and (t.goal[t.episode >= 2] != first).all()
    net = make_config("casog", "smoke", **{"net.downsample": 1, "net.observation": "target"}).net
    data = DeviceData(t, torch.device("cpu"), net)
    rows = torch.arange(len(t))
    b = data.batch(rows)
    assert b.obs.shape[1] == 5
    want = {g: torch.as_tensor(target_mask(ph.shape, tuple(ph.nodes[n])), dtype=b.obs.dtype)
            for g, n in zip(sorted(set(t.goal.tolist())), sorted([ph.target_node, other]), strict=True)}
    for i in (0, len(t) - 1):
        g = int(t.goal[i])
        hit = [k for k, m in want.items() if torch.equal(b.obs[i, 4], m)]
        assert hit == [g] or len(want) == 2  # the disc of the episode's own target
        assert torch.equal(b.obs[i, 4], b.obs[len(t) + i, 4])  # o_t and o_{t+1} see the same target
    paper = DeviceData(t, torch.device("cpu"), make_config("casog", "smoke").net)
    assert paper.batch(rows).obs.shape[1] == 4


def test_phantom_seed_sets_are_disjoint_and_reserved():
    assert not set(HELD_OUT_PHANTOM_SEEDS) & set(VALIDATION_PHANTOM_SEEDS)
    assert all(s in RESERVED for s in HELD_OUT_PHANTOM_SEEDS + VALIDATION_PHANTOM_SEEDS)
    assert training_phantom_seeds(3, 4) == [30000, 30001, 30002, 30003]
    with pytest.raises(ValueError, match="reserved"):
        training_phantom_seeds(80, 2)
    assert parse_phantom_seeds("held-out") == list(HELD_OUT_PHANTOM_SEEDS)
    assert parse_phantom_seeds("3, 7,10-12") == [3, 7, 10, 11, 12]
    for bad in ("", "a", "5-2", "-3"):
        with pytest.raises(ValueError):
            parse_phantom_seeds(bad)


def test_dataset_of_many_phantoms_records_its_seeds_and_targets(tmp_path):
    paths = generate_phantoms_dataset(tmp_path, 2, seed=2, targets_per_phantom=2, deliveries=1)
    assert len(paths) == 2 * 2 * 7
    info = json.loads((tmp_path / DATASET_INFO).read_text())
    assert info["phantom_seeds"] == [20000, 20001] and all(len(p["targets"]) == 2 for p in info["phantoms"])
    ds = load_dataset(tmp_path)
    assert sorted(ds.phantoms) == ["generated-20000", "generated-20001"]
    sent = [e for e in ds.episodes if "target" in e.meta]
    assert len(sent) == 14 and {e.meta["phantom_seed"] for e in ds.episodes} == {20000, 20001}
    # behaviour as on the default phantom: the volunteers deliver nearly always
    assert np.mean([e.success for e in ds.episodes]) >= 0.85
    t = Transitions.from_episodes(ds.episodes, ds.phantoms)
    assert t.targets.shape[0] == 4


def test_evaluation_over_phantoms_names_each_phantom():
    phs = generated_phantoms([5, 6])
    results = evaluate(lambda o, po, pa: np.zeros(len(o), dtype=np.int64), n=2, seeds=[0], phantoms=phs,
                       observation="target")
    assert [r.phantom for r in results] == ["generated-5", "generated-6"]
    report = EvalReport.of(results)
    assert report.phantoms == ["generated-5", "generated-6"] and report.n_episodes == 4 and report.seeds == [0]
    back = EvalReport.from_dict(json.loads(report.to_json()))
    assert [r.phantom for r in back.per_seed] == report.phantoms
    one = EvalReport.of(evaluate(lambda o, po, pa: np.zeros(len(o), dtype=np.int64), n=2, seeds=[0]))
    d = one.to_dict()
    assert "phantoms" not in d and "phantom" not in d["per_seed"][0]  # the one-phantom schema as before


def _target_accuracy(model_dir, t):
    policy = load_policy(model_dir)
    b = DeviceData(t, torch.device("cpu"), policy.cfg.net).batch(torch.arange(len(t)))
    x = b.x[: len(t)].to(torch.uint8)  # (N, 4 or 5, h, w) at the network's input size
    net = policy.net
    with torch.no_grad():
        p = policy._probs(net, net.features(x.float(), b.prev_action), policy.cfg)
    return float((p.argmax(-1).numpy() == target_right_actions(t)).mean())


def test_the_target_channel_beats_a_policy_that_ignores_it(tmp_path):
    """Two targets the frames do not show: with the channel BC learns the rule; without it no policy can
    be right more than about half of the time."""
    t = two_target_transitions(n_episodes=16, steps=20, seed=3)
    test = two_target_transitions(n_episodes=8, steps=20, seed=90)
    acc = {}
    for obs in ("target", "paper"):
        cfg = make_config("bc", "smoke", pretrain_steps=300, batch_size=32, lr_imitation=3e-3, lr_encoder=1e-3,
                          eval_every=300, log_every=100, checkpoint_every=300, **{"net.observation": obs})
        train(cfg, t, tmp_path / obs, progress=False)
        acc[obs] = _target_accuracy(tmp_path / obs, test)
    assert acc["target"] > 0.9 and acc["paper"] < 0.7, acc


def test_casog_trains_and_acts_with_the_target_channel(tmp_path):
    t = two_target_transitions(n_episodes=6, steps=10, seed=4)
    train(make_config("casog", "smoke", **{"net.observation": "target"}), t, tmp_path, progress=False)
    policy = load_policy(tmp_path)
    assert policy.observation == "target"
    env = GuidewireDeliveryEnv(observation="target")
    obs, _ = env.reset(seed=0)
    a, p = policy.act(obs)
    assert 0 <= a < 10 and p.shape == (10,)
    with pytest.raises(ValueError, match=r"obs must be \(N, 3"):
        policy.act(obs[:2])


def test_a_failed_delivery_says_at_which_bifurcation():
    ph = Phantom.default()
    bifs = ph.bifurcations_on_path()
    assert [ph.bifurcation_ahead(b)[1] for b in bifs] == ["two-way", "two-way", "two-way", "triple"]
    assert ph.bifurcation_ahead(ph.outset_node) == (0, "two-way")
    wrong = next(c for c in ph.tree.children[bifs[1]] if not ph.tree.on_path[c])
    assert ph.bifurcation_ahead(wrong) == (1, "two-way")  # in the wrong branch taken at the second
    assert ph.bifurcation_ahead(ph.target_node) == (4, "past the last")
    # always backward: the wire never gets past the first bifurcation and the delivery runs out of steps
    back = evaluate(lambda o, po, pa: np.full(len(o), 5, dtype=np.int64), n=2, seeds=[0])[0]
    assert all(d.failed_at == 0 and d.failed_kind == "two-way" for d in back.deliveries)


def test_casog_eval_on_a_dataset_folder_evaluates_exactly_its_phantoms_and_targets(tmp_path):
    """`casog eval --phantoms-from DATA_DIR` (what the service's worker runs as "seen"): each phantom of the
    folder, whatever it is (here one registered from a mask image, no generator seed), to each target its
    episodes went to; a phantom file on its own goes to its own target; --phantoms with it is refused."""
    import cv2
    from typer.testing import CliRunner

    from casog.cli import app
    from casog.data.dataset import write_dataset
    from casog.demos.generate import record_episode
    from casog.evaluate import dataset_phantoms

    cv2.imwrite(str(tmp_path / "lab.png"), Phantom.default().vessel_mask.astype(np.uint8) * 255)
    lab = Phantom.from_mask(tmp_path / "lab.png", (70, 139), (33, 31), pid="lab-bench")
    other = lab.with_target(lab.target_candidates()[0])
    assert other.target_node != lab.target_node
    eps = [record_episode(GuidewireDeliveryEnv(lab), lambda o: 0, seed=s, meta={"operator_id": "op"},
                          options=None if s == 0 else {"target": other.target_node}) for s in (0, 1, 2)]
    data = tmp_path / "data"
    write_dataset(data, eps, [lab])
    Phantom.generate(7).save(tmp_path / "loose")  # a phantom file of its own, not in the dataset

    goals = dataset_phantoms(data)
    assert [(g.id, g.target_node) for g in goals] == sorted([("lab-bench", lab.target_node),
                                                              ("lab-bench", other.target_node)])
    model = tmp_path / "model"
    t = two_target_transitions(n_episodes=2, steps=4, seed=1)
    train(make_config("bc", "smoke", pretrain_steps=2, eval_every=2, log_every=2, checkpoint_every=2,
                      **{"net.observation": "target"}), t, model, progress=False)
    runner = CliRunner(env={"COLUMNS": "300"})  # the error box in one line
    res = runner.invoke(app, ["eval", str(model), "--n", "1", "--seeds", "0", "--phantoms-from", str(data),
                              "--phantoms-from", str(tmp_path / "loose" / "generated-7.json"),
                              "--json", str(tmp_path / "e.json")])
    assert res.exit_code == 0, res.output
    report = EvalReport.from_dict(json.loads((tmp_path / "e.json").read_text()))
    assert report.phantoms == ["lab-bench", "generated-7"]
    assert [r.phantom for r in report.per_seed] == ["lab-bench", "lab-bench", "generated-7"]
    assert report.n_episodes == 3
    res = runner.invoke(app, ["eval", str(model), "--phantoms-from", str(data), "--phantoms", "held-out"])
    assert res.exit_code != 0 and "not both" in res.output
    res = runner.invoke(app, ["eval", str(model), "--phantoms-from", str(tmp_path / "nowhere")])
    assert res.exit_code != 0 and "neither a dataset folder" in res.output

    # --plan: several evaluations in one process, each entry's keys over the command line's; one that fails
    # is said and the rest still run (exit 1); a malformed plan runs nothing (exit 2)
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps([
        {"json": str(tmp_path / "p-default.json")},
        {"json": str(tmp_path / "p-missing.json"), "phantoms_from": [str(tmp_path / "nowhere")]},
        {"json": str(tmp_path / "p-lab.json"), "selection": "controls", "seeds": [0, 1], "phantoms_from": [str(data)]},
    ]))
    res = runner.invoke(app, ["eval", str(model), "--n", "1", "--seeds", "0", "--plan", str(plan)])
    assert res.exit_code == 1 and "evaluation 1" in res.output and "neither a dataset folder" in res.output
    default = EvalReport.from_dict(json.loads((tmp_path / "p-default.json").read_text()))
    assert (default.selection, default.n_episodes, default.seeds, default.phantoms) == ("greedy", 1, [0], [])
    lab_report = EvalReport.from_dict(json.loads((tmp_path / "p-lab.json").read_text()))
    assert (lab_report.selection, lab_report.n_episodes, lab_report.seeds) == ("controls", 4, [0, 1])
    assert lab_report.phantoms == ["lab-bench"] and not (tmp_path / "p-missing.json").exists()
    for bad in ([{"json": str(tmp_path / "x.json"), "selectoin": "greedy"}], [], {"json": "x"},
                [{"json": str(tmp_path / "x.json"), "phantoms": "held-out", "phantoms_from": [str(data)]}]):
        plan.write_text(json.dumps(bad))
        res = runner.invoke(app, ["eval", str(model), "--plan", str(plan)])
        assert res.exit_code == 2 and "--plan" in res.output and not (tmp_path / "x.json").exists(), res.output
