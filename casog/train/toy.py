"""A synthetic ``Transitions`` set for tests and benchmarks, with a task a policy can learn.

Each frame's guidewire mask holds a square in one of four quadrants; the "right" action is
``RULE[quadrant]``. The behaviour takes the right action with probability ``p_correct``, a fixed wrong
"habit" action ``HABIT[quadrant]`` with probability ``p_habit``, and a uniform random one otherwise;
the reward is +1 for the right action and −1 for any other. With ``p_habit = 0`` both imitation (the
right action is the mode) and Q-learning find the rule; with a habit more frequent than the right
action, imitation learns the habit and only the reward tells the rule — a policy that beats its
behaviour there has learned from the reward. Episodes end terminally (done) or
are truncated at random, the vessel mask is a random blob per phantom.
"""

from __future__ import annotations

import numpy as np

from casog.data.transitions import Transitions
from casog.sim.actions import START_ACTION

RULE = (0, 3, 5, 8)  # quadrant (top-left, top-right, bottom-left, bottom-right) → right action
HABIT = (1, 4, 6, 9)  # quadrant → the behaviour's habitual wrong action (with p_habit)


def toy_frame(quadrant: int, shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """A square of side H/4 in ``quadrant``, jittered by a few pixels."""
    h, w = shape
    img = np.zeros(shape, dtype=bool)
    side = max(2, h // 4)
    jitter = max(1, h // 35)
    r0 = (h // 8 if quadrant < 2 else h // 2 + h // 8) + rng.integers(-jitter, jitter + 1)
    c0 = (w // 8 if quadrant % 2 == 0 else w // 2 + w // 8) + rng.integers(-jitter, jitter + 1)
    img[max(r0, 0):r0 + side, max(c0, 0):c0 + side] = True
    return img


def toy_transitions(n_episodes: int = 8, steps: int = 20, image_shape: tuple[int, int] = (140, 140),
                    seed: int = 0, p_correct: float = 0.6, n_phantoms: int = 2, p_habit: float = 0.0) -> Transitions:
    """``n_episodes`` × ``steps`` transitions on ``image_shape`` masks (see the module docstring)."""
    rng = np.random.default_rng(seed)
    h, w = image_shape
    vessels = np.stack([np.packbits(rng.random(h * w) < 0.3) for _ in range(n_phantoms)])
    frames, cols = [], {k: [] for k in Transitions.PER_TRANSITION if k != "goal"}  # no targets here
    offset = 0
    success = np.zeros(n_episodes, dtype=bool)
    for e in range(n_episodes):
        quads = rng.integers(0, 4, steps + 1)
        frames += [np.packbits(toy_frame(int(q), image_shape, rng).reshape(-1)) for q in quads]
        right = np.asarray(RULE)[quads[:-1]]
        u = rng.random(steps)
        habit = np.asarray(HABIT)[quads[:-1]]
        actions = np.where(u < p_correct, right,
                           np.where(u < p_correct + p_habit, habit, rng.integers(0, 10, steps)))
        t = np.arange(steps)
        cols["frame"].append(offset + t)
        cols["prev_frame"].append(offset + np.maximum(t - 1, 0))
        cols["next_frame"].append(offset + t + 1)
        cols["phantom"].append(np.full(steps, e % n_phantoms))
        cols["prev_action"].append(np.concatenate([[START_ACTION], actions[:-1]]))
        cols["action"].append(actions)
        cols["reward"].append(np.where(actions == right, 1.0, -1.0).astype(np.float32))
        done = np.zeros(steps, dtype=bool)
        done[-1] = success[e] = bool(rng.random() < 0.75)
        cols["done"].append(done)
        cols["episode"].append(np.full(steps, e))
        cols["step"].append(t)
        cols["tip"].append(rng.uniform(0, w, (steps, 2)).astype(np.float32))
        offset += steps + 1
    arrays = {k: np.concatenate(v) for k, v in cols.items()}
    for k in ("prev_frame", "frame", "next_frame", "phantom", "prev_action", "action", "episode", "step"):
        arrays[k] = arrays[k].astype(np.int64)
    t = Transitions(frames=np.stack(frames), vessels=vessels, image_shape=tuple(image_shape), **arrays)
    t.episode_success = success  # per-episode outcomes, read by successful_only (BC)
    return t


def right_actions(t: Transitions) -> np.ndarray:
    """The rule's action for every transition of a toy set (N,), read back from its frames."""
    h, w = t.image_shape
    img = np.unpackbits(t.frames[t.frame], axis=1)[:, : h * w].reshape(-1, h, w)
    rows, cols = img.any(2), img.any(1)
    r = rows.argmax(1) >= h // 2
    c = cols.argmax(1) >= w // 2
    return np.asarray(RULE)[2 * r + c]


TARGET_RULE = (0, 5)
"""Two-target toy (:func:`two_target_transitions`): target on the left → action 0, on the right → 5."""


def two_target_transitions(n_episodes: int = 12, steps: int = 20, image_shape: tuple[int, int] = (140, 140),
                           seed: int = 0, p_correct: float = 0.7) -> Transitions:
    """A toy task that only the target channel can solve: each episode goes to one of two targets (a disc
    at the left or the right of the image, ``Transitions.targets``); the guidewire frames are those of
    :func:`toy_transitions` and say nothing about the target; the right action is
    ``TARGET_RULE[side]``; a_{t−1} is always the start token (the behaviour's previous action would tell
    the target). A policy that ignores the target is right at most half of the time."""
    from casog.sim.observation import target_mask

    t = toy_transitions(n_episodes, steps, image_shape, seed, p_correct=0.0)
    rng = np.random.default_rng(seed + 1)
    h, w = image_shape
    t.targets = np.stack([np.packbits(target_mask(image_shape, (x, h / 2), radius=max(2.0, h / 10)).reshape(-1))
                          for x in (w / 6, 5 * w / 6)])
    side = rng.permutation(np.arange(n_episodes) % 2)  # as many episodes to each target
    t.episode_success = np.ones(n_episodes, dtype=bool)  # every episode reaches its target (BC keeps all)
    t.goal = side[t.episode].astype(np.int64)
    right = np.asarray(TARGET_RULE)[t.goal]
    t.action = np.where(rng.random(len(t)) < p_correct, right, rng.integers(0, 10, len(t))).astype(np.int64)
    # a_{t−1} would tell the target (the behaviour repeats the right action): every step sees the start token
    t.prev_action = np.full(len(t), START_ACTION, dtype=np.int64)
    t.reward = np.where(t.action == right, 1.0, -1.0).astype(np.float32)
    return t


def target_right_actions(t: Transitions) -> np.ndarray:
    """The two-target rule's action for every transition of :func:`two_target_transitions` (N,)."""
    return np.asarray(TARGET_RULE)[t.goal]
