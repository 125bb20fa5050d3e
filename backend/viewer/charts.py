"""What one tab reads off per step: four uPlot charts (TD error, reward, torque, action; A blue, B red)
with a point at the current step, and the step table (each episode's step, action, the chosen model's
greedy action — ≠ where it is not the recorded one — reward, torque and TD error)."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import viser

from backend.viewer import data
from backend.viewer.scene import Shown
from casog.sim.actions import ACTION_NAMES

COLOURS = {"a": "#1f77b4", "b": "#d62728"}
PLOTS = (("td_error", "TD error"), ("reward", "reward"), ("torque", "torque"), ("action", "action"))


class Charts:
    """The time-series charts, added to the GUI folder open where this is made."""

    def __init__(self, gui: viser.GuiApi):
        empty = (np.arange(2.0), np.zeros(2))  # replaced when episodes load
        self.plots = {key: gui.add_uplot(empty, ({"label": "step"}, {"label": "A"}), title=title, aspect=2.0,
                                         scales={"x": {"time": False}})
                      for key, title in PLOTS}

    def set_data(self, shown: Iterable[Shown], last: int) -> None:
        """Each chart's data for the episodes just loaded (steps 0..``last``), the marker at step 0."""
        shown = list(shown)
        for key, arrays in _plot_data(shown, last).items():
            # an explicit x range: viser's chart keeps the placeholder's 0..1 when data come after it mounted
            self.plots[key].scales = {"x": {"time": False, "range": (0.0, float(max(last, 1)))}}
            self.plots[key].series = _plot_series(shown, key, 0)
            self.plots[key].data = arrays

    def mark(self, shown: Iterable[Shown], t: int) -> None:
        """Move the markers to step ``t``: a series-options update only (the data stay as sent at load)."""
        shown = list(shown)
        if not shown:
            return
        for key, _ in PLOTS:
            self.plots[key].series = _plot_series(shown, key, t)


def _plot_data(shown: list[Shown], last: int) -> dict[str, tuple[np.ndarray, ...]]:
    """Per chart: steps, then each shown episode's values (no NaN: see ``data.plot_values``) twice —
    once as the line, once for the marker series that draws only the current step's point."""
    n = last + 1
    out = {}
    for key, _ in PLOTS:
        arrays = [np.arange(n, dtype=np.float64)]
        for s in shown:
            v = data.plot_values(getattr(s.ep, key), n)
            arrays += [v, v]
        out[key] = tuple(arrays)
    return out


def _plot_series(shown: list[Shown], key: str, t: int) -> tuple[dict, ...]:
    series: list[dict] = [{"label": "step"}]
    for s in shown:
        c, name = COLOURS[s.key], s.key.upper()
        has = bool(np.isfinite(getattr(s.ep, key)).any())
        series += [{"label": name, "stroke": c, "width": 1.5, "show": has},
                   {"label": f"{name} at step", "stroke": c, "width": 0, "show": has,
                    "points": {"show": True, "size": 9, "fill": c, "filter": (min(t, s.ep.length),)}}]
    return tuple(series)


def step_table(shown: Iterable[Shown], t: int) -> str:
    """The step table at step ``t`` (markdown), a row per shown episode (B holds its last step past its end):
    the actions first (recorded, the model's greedy), then the numbers, as two tables that fit the panel."""
    fmt = lambda v: "—" if np.isnan(v) else f"{v:.3g}"  # noqa: E731
    actions, numbers = [], []
    for s in shown:
        ts, ep = min(t, s.ep.length), s.ep
        a = ep.action[ts]
        act = "—" if np.isnan(a) else ACTION_NAMES[int(a)]
        g = np.nan if ep.greedy is None else ep.greedy[ts]
        model = "—" if np.isnan(g) else ACTION_NAMES[int(g)] + ("" if np.isnan(a) or int(g) == int(a) else " ≠")
        actions.append(f"| {s.key.upper()} | {ts}/{ep.length} | {act} | {model} |")
        numbers.append(f"| {s.key.upper()} | {fmt(ep.reward[ts])} | {fmt(ep.torque[ts])} | {fmt(ep.td_error[ts])} |")
    if not actions:
        return "No episode chosen."
    return ("| | step | action | model's greedy |\n|---|---|---|---|\n" + "\n".join(actions)
            + "\n\n| | reward | torque | TD |\n|---|---|---|---|\n" + "\n".join(numbers))
