"""The one action table: index -> (name, translation, rotation), used by the simulator, the
synthetic volunteers, the networks, the dataset statistics and the platform.

The paper's action space: {forward, backward} x {no rotation, slow CW, fast CW, slow CCW, fast CCW},
each command held for 0.5 s. ``START_ACTION`` is the special a_0 the networks receive at the first
step of an episode; a policy can never select it.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Action:
    index: int
    name: str
    translation: int  # +1 forward, -1 backward
    rotation: int  # signed speed level: +1 slow CW, +2 fast CW, -1 slow CCW, -2 fast CCW, 0 none

    @property
    def fast(self) -> bool:
        return abs(self.rotation) == 2

    @property
    def slow(self) -> bool:
        return abs(self.rotation) == 1


_ROTATIONS = (("", 0), ("_slow_cw", 1), ("_fast_cw", 2), ("_slow_ccw", -1), ("_fast_ccw", -2))

ACTIONS: tuple[Action, ...] = tuple(
    Action(5 * b + r, f"{direction}{suffix}", translation, rotation)
    for b, (direction, translation) in enumerate((("forward", 1), ("backward", -1)))
    for r, (suffix, rotation) in enumerate(_ROTATIONS)
)
N_ACTIONS = len(ACTIONS)  # 10 selectable actions
START_ACTION = N_ACTIONS  # index 10: the start token a_0
N_ACTION_TOKENS = N_ACTIONS + 1  # size of the one-hot a_{t-1} input
ACTION_NAMES: tuple[str, ...] = tuple(a.name for a in ACTIONS) + ("start",)


def action_index(translation: int, rotation: int) -> int:
    """The index of the action with this translation (+1/-1) and signed rotation level (-2..2)."""
    for a in ACTIONS:
        if a.translation == translation and a.rotation == rotation:
            return a.index
    raise ValueError(f"no action with translation={translation}, rotation={rotation}")
