"""Dataset statistics in the layout of the paper's table "Manipulation differences among volunteers"."""

from __future__ import annotations

from collections import defaultdict
from dataclasses import asdict, dataclass

import numpy as np

from casog.data.episode import Episode
from casog.sim.actions import ACTIONS

FAST = np.array([a.fast for a in ACTIONS])
SLOW = np.array([a.slow for a in ACTIONS])
BACKWARD = np.array([a.translation < 0 for a in ACTIONS])


@dataclass(frozen=True)
class EpisodeStats:
    success: bool
    steps: int
    backward_steps: int
    reward: float
    fast_rotations: int
    slow_rotations: int


def episode_stats(ep: Episode) -> EpisodeStats:
    a = ep.actions
    return EpisodeStats(
        ep.success, ep.length, int(BACKWARD[a].sum()), ep.total_reward, int(FAST[a].sum()), int(SLOW[a].sum())
    )


@dataclass(frozen=True)
class GroupStats:
    """One column of the paper's volunteer table (or its "Mean" column)."""

    operator: str
    episodes: int
    successes: int
    mean_backward_steps: float  # over successful deliveries
    mean_episode_reward: float  # over all deliveries
    mean_fast_rotations: float
    mean_slow_rotations: float
    steps: int

    @property
    def success_rate(self) -> float:
        return self.successes / self.episodes if self.episodes else 0.0


def group_stats(name: str, stats: list[EpisodeStats]) -> GroupStats:
    ok = [s for s in stats if s.success]
    return GroupStats(
        name,
        len(stats),
        len(ok),
        float(np.mean([s.backward_steps for s in ok])) if ok else float("nan"),
        float(np.mean([s.reward for s in stats])),
        float(np.mean([s.fast_rotations for s in stats])),
        float(np.mean([s.slow_rotations for s in stats])),
        int(sum(s.steps for s in stats)),
    )


def volunteer_table(episodes: list[Episode]) -> list[GroupStats]:
    """Per-operator rows (sorted by operator id) followed by the "Mean" row over all episodes."""
    by_op: dict[str, list[EpisodeStats]] = defaultdict(list)
    for ep in episodes:
        by_op[str(ep.meta["operator_id"])].append(episode_stats(ep))
    rows = [group_stats(op, by_op[op]) for op in sorted(by_op)]
    rows.append(group_stats("Mean", [s for op in sorted(by_op) for s in by_op[op]]))
    return rows


def format_table(rows: list[GroupStats]) -> str:
    """The paper's layout: one column per volunteer, metrics as rows (Markdown)."""
    head = "| Volunteer performance | " + " | ".join(r.operator for r in rows) + " |"
    sep = "|---" * (len(rows) + 1) + "|"

    def line(label: str, fmt) -> str:
        return f"| {label} | " + " | ".join(fmt(r) for r in rows) + " |"

    return "\n".join(
        [
            head,
            sep,
            line("Success rate", lambda r: f"{r.successes}/{r.episodes}"),
            line("Mean backward steps", lambda r: f"{r.mean_backward_steps:.2f}"),
            line("Mean episode reward", lambda r: f"{r.mean_episode_reward:.2f}"),
            line("Mean high-speed rotation", lambda r: f"{r.mean_fast_rotations:.2f}"),
            line("Mean low-speed rotation", lambda r: f"{r.mean_slow_rotations:.2f}"),
            line("Steps", lambda r: f"{r.steps}"),
        ]
    )


def table_json(rows: list[GroupStats]) -> list[dict]:
    return [asdict(r) | {"success_rate": r.success_rate} for r in rows]
