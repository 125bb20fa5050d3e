"""One tab's playback: the step slider (0..the longer episode's last step), Play/Pause, speed (relative to
the robot's pace of one step per 0.5 s) and loop (else it stops on the last step). The player thread of
``app.ReplayViewer`` calls :meth:`Playback.tick` every ``TICK_S``; the arithmetic is ``data.advance`` and
``data.step_of``."""

from __future__ import annotations

import threading
from collections.abc import Callable

import viser

from backend.viewer import data

SPEEDS = ("0.25×", "0.5×", "1×", "2×", "4×", "8×")
"""Playback speed relative to the robot's pace (one step per 0.5 s)."""
TICK_S = 0.05


class Playback:
    """The playback widgets, added to the GUI folder open where this is made; ``show(t)`` puts step ``t``
    on screen (called under ``lock``, which the tab's other handlers hold too)."""

    def __init__(self, gui: viser.GuiApi, lock: threading.RLock, show: Callable[[int], None]):
        self.lock, self.show = lock, show
        self.position = 0.0  # in steps, fractional between ticks
        self.playing = False
        self.last = 0
        self.gui_step = gui.add_slider("Step", min=0, max=1, step=1, initial_value=0)
        self.gui_play = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
        self.gui_speed = gui.add_dropdown("Speed", SPEEDS, initial_value="1×")
        self.gui_loop = gui.add_checkbox("Loop", initial_value=False)
        self.gui_step.on_update(lambda _: self._on_slider())
        self.gui_play.on_click(lambda _: self.set_playing(not self.playing))

    def rewind(self, last: int) -> None:
        """Steps 0..``last`` from now on (new episodes), and step 0 shown."""
        with self.lock:
            self.last = last
            self.gui_step.max = max(last, 1)
            self.position = 0.0
            if self.gui_step.value != 0:
                self.gui_step.value = 0  # shows step 0 through the slider's callback
            else:
                self.show(0)

    def _on_slider(self) -> None:
        with self.lock:
            t = int(self.gui_step.value)
            if data.step_of(self.position, self.last) != t:
                self.position = float(t)
            self.show(t)

    def set_playing(self, playing: bool) -> None:
        with self.lock:
            if playing and data.step_of(self.position, self.last) >= self.last and not self.gui_loop.value:
                self.position = 0.0  # play again from the start
            self.playing = playing and self.last > 0
            self.gui_play.label = "Pause" if self.playing else "Play"
            self.gui_play.icon = viser.Icon.PLAYER_PAUSE if self.playing else viser.Icon.PLAYER_PLAY

    def tick(self, dt: float) -> None:
        """Advance by ``dt`` seconds of play, if playing."""
        with self.lock:
            if not self.playing:
                return
            speed = float(self.gui_speed.value.rstrip("×"))
            self.position, still = data.advance(self.position, speed, dt, self.last, self.gui_loop.value)
            t = data.step_of(self.position, self.last)
            if t != self.gui_step.value:
                self.gui_step.value = t
            if not still:
                self.set_playing(False)
