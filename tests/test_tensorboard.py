"""TensorBoard event files from the trainer, read back with TensorBoard's own reader."""

import json
from collections import defaultdict

import numpy as np
import pytest
import torch

pytest.importorskip("tensorboard", reason="tensorboard is an optional extra: "
                    "pip install -c constraints.txt -e '.[tensorboard]'")
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator  # noqa: E402

from casog.train import make_config, train  # noqa: E402
from casog.train.toy import toy_transitions  # noqa: E402
from casog.train.trainer import METRICS_FILE, TENSORBOARD_DIR  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def toy():
    return toy_transitions(n_episodes=4, steps=10, seed=0)


def _expected(lines: list[dict]) -> dict[str, list[tuple[int, float]]]:
    out = defaultdict(list)
    for line in lines:
        for k, v in line.items():
            if k != "step" and isinstance(v, (int, float)) and not isinstance(v, bool):
                out[f"{line['kind']}/{k}"].append((line["step"], v))
    return out


def _events(run) -> EventAccumulator:
    acc = EventAccumulator(str(run / TENSORBOARD_DIR), size_guidance={"scalars": 0})
    acc.Reload()
    return acc


def _assert_events_match_metrics(run) -> None:
    lines = [json.loads(ln) for ln in (run / METRICS_FILE).read_text().splitlines()]
    expected = _expected(lines)
    acc = _events(run)
    assert set(acc.Tags()["scalars"]) == set(expected)
    assert {"train/critic", "train/imitation", "eval/td_train"} <= set(expected)
    for tag, points in expected.items():
        got = acc.Scalars(tag)
        assert [e.step for e in got] == [s for s, _ in points], tag
        np.testing.assert_array_equal(np.float32([e.value for e in got]), np.float32([v for _, v in points]))


def test_every_metrics_line_becomes_scalars_and_reruns_do_not_duplicate(toy, tmp_path):
    run = tmp_path / "run"
    train(make_config("casog", "smoke"), toy, run, progress=False)
    _assert_events_match_metrics(run)
    # a fresh run in the same folder replaces the curves; a preempted one resumes them without repeats
    train(make_config("casog", "smoke", seed=1), toy, run, progress=False, stop_at=6)
    train(make_config("casog", "smoke", seed=1), toy, run, progress=False, resume=True)
    _assert_events_match_metrics(run)


def test_off_by_config(toy, tmp_path):
    train(make_config("casog", "smoke", tensorboard=False), toy, tmp_path / "run", progress=False)
    assert (tmp_path / "run" / METRICS_FILE).exists()
    assert not (tmp_path / "run" / TENSORBOARD_DIR).exists()
