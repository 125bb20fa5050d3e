"""The replay viewer process: one viser server per deployment (``casog viewer``), one ``Session`` per tab.

Each browser tab chooses episode A (and optionally B, drawn beside it, e.g. a volunteer's and the policy's
delivery from the same start) and the model whose TD errors colour it; a step slider, play/pause, speed and
loop drive both. The scene holds, per episode, the phantom (vessel pixels, centerline), the dataset-wide
mean TD error by tip position as a heatmap under it, the trajectory coloured by the per-step TD error, the
guidewire of every step (one hidden node per step, ``/episode/a/step_12/wire``, swapped in
``client.atomic()``) and the tip. Four uPlot charts (TD error, reward, torque, action) mark the step.

Everything shown is computed by ``backend.viewer.data``; this module only puts it on screen. viser has no
authentication: bind it to localhost; people reach it through the service's ``/viewer/`` proxy.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from urllib.parse import parse_qsl, urlsplit

import numpy as np
import viser

from backend.errors import NotFound
from backend.runtime import Runtime
from backend.viewer import data
from backend.viewer.proxy import CHALLENGE_HEADER, PRESELECT_KEYS, PROOF_HEADER, instance_key, prove
from casog.sim.actions import ACTION_NAMES

log = logging.getLogger("casog.viewer")

NONE = "(none)"
SPEEDS = ("0.25×", "0.5×", "1×", "2×", "4×", "8×")
"""Playback speed relative to the robot's pace (one step per 0.5 s)."""
TICK_S = 0.05
COLOURS = {"a": "#1f77b4", "b": "#d62728"}
PLOTS = (("td_error", "TD error"), ("reward", "reward"), ("torque", "torque"), ("action", "action"))
HEATMAP_CELL_PX = 5


def connection_query(server: viser.ViserServer, client: viser.ClientHandle) -> dict[str, int]:
    """``episode``/``model``/``compare`` from the query of the client's websocket request.

    viser (1.x) gives a client handle no request data, so this reads its websocket server's connection
    table — private, hence defensive: anything unexpected gives no preselection (the protocol smoke test
    in tests/backend/test_viewer.py fails if a viser upgrade breaks it)."""
    try:
        path = server._websock_server._live_connections[client.client_id].request.path  # noqa: SLF001
    except (AttributeError, KeyError, TypeError):
        return {}
    return {k: int(v) for k, v in parse_qsl(urlsplit(path).query) if k in PRESELECT_KEYS and v.isdigit()}


@dataclass
class Shown:
    """One episode on screen: its data and where it sits."""

    ep: data.EpisodeData
    key: str  # "a" | "b"
    offset: tuple[float, float]
    nodes: dict = field(default_factory=dict)  # phantom, centerline, heatmap, trajectory, tip, label handles
    wire_nodes: list = field(default_factory=list)  # one hidden point cloud per step
    shown_step: int | None = None


class Session:
    """What one browser tab sees and controls."""

    def __init__(self, viewer: ReplayViewer, client: viser.ClientHandle, query: dict[str, int]):
        self.viewer, self.client, self.rt = viewer, client, viewer.rt
        self.lock = threading.RLock()
        self.position = 0.0
        self.playing = False
        self.shown: dict[str, Shown] = {}
        self.td_vmax = 1.0
        with self.rt.sessions() as db:
            self.episode_label = dict(data.episode_choices(db))
            self.model_label = dict(data.model_choices(db))
            default_model = data.default_model(db)
        self._build_gui(query, default_model)
        self.reload()

    # ---- GUI -------------------------------------------------------------------------------------------

    def _add_episode(self, episode_id: int | None) -> None:
        """Make a preselected episode choosable even when it is older than the list holds."""
        if episode_id is None or episode_id in self.episode_label:
            return
        with self.rt.sessions() as db:
            try:
                row = data.episodes.get(db, episode_id)
            except NotFound:
                return
            self.episode_label[episode_id] = data.episode_label(row.id, row.operator.anon_id, row.outcome,
                                                                row.length)

    def _build_gui(self, query: dict[str, int], default_model: int | None) -> None:
        gui = self.client.gui
        # Docked, the panel takes its width from the canvas instead of floating over the scene's right part,
        # where episode B and its label are drawn.
        gui.main_panel.dock_right()
        want_a, want_b = query.get("episode"), query.get("compare")
        model = query.get("model", default_model)
        self._add_episode(want_a)
        self._add_episode(want_b)
        opts = [self.episode_label[i] for i in sorted(self.episode_label)] or [NONE]
        with gui.add_folder("Episodes"):
            self.gui_a = gui.add_dropdown("Episode A", opts, initial_value=self.episode_label.get(want_a, opts[-1]))
            self.gui_b = gui.add_dropdown("Episode B (beside A)", [NONE, *opts],
                                          initial_value=self.episode_label.get(want_b, NONE))
            model_opts = [NONE, *(self.model_label[i] for i in sorted(self.model_label))]
            self.gui_model = gui.add_dropdown("TD model", model_opts,
                                              initial_value=self.model_label.get(model, NONE))
            self.gui_refresh = gui.add_button("Refresh lists", icon=viser.Icon.REFRESH,
                                              hint="episodes and models stored since this tab opened")
        with gui.add_folder("Playback"):
            self.gui_step = gui.add_slider("Step", min=0, max=1, step=1, initial_value=0)
            self.gui_play = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
            self.gui_speed = gui.add_dropdown("Speed", SPEEDS, initial_value="1×")
            self.gui_loop = gui.add_checkbox("Loop", initial_value=False)
            self.gui_info = gui.add_markdown("")
        with gui.add_folder("Layers"):
            self.gui_heat = gui.add_checkbox("Dataset TD by tip", initial_value=True)
            self.gui_traj = gui.add_checkbox("TD along trajectory", initial_value=True)
            self.gui_legend = gui.add_markdown("")
        with gui.add_folder("Time series"):
            empty = (np.arange(2.0), np.zeros(2))  # replaced when episodes load
            self.plots = {key: gui.add_uplot(empty, ({"label": "step"}, {"label": "A"}), title=title, aspect=2.0,
                                             scales={"x": {"time": False}})
                          for key, title in PLOTS}

        for handle in (self.gui_a, self.gui_b, self.gui_model):
            handle.on_update(lambda _: self.reload())
        self.gui_refresh.on_click(lambda _: self.refresh_lists())
        self.gui_step.on_update(lambda _: self._on_slider())
        self.gui_play.on_click(lambda _: self.set_playing(not self.playing))
        self.gui_heat.on_update(lambda _: self._set_visible("heatmap", self.gui_heat.value))
        self.gui_traj.on_update(lambda _: self._set_visible("trajectory", self.gui_traj.value))

    def refresh_lists(self) -> None:
        """Re-read the episodes and models stored since the tab opened (what is chosen stays)."""
        with self.lock, self.rt.sessions() as db:
            episodes, models_ = data.episode_choices(db), data.model_choices(db)
        with self.lock:
            self.episode_label.update(episodes)
            self.model_label.update(models_)
            opts = [self.episode_label[i] for i in sorted(self.episode_label)] or [NONE]
            self.gui_a.options = opts
            self.gui_b.options = [NONE, *opts]
            self.gui_model.options = [NONE, *(self.model_label[i] for i in sorted(self.model_label))]

    def _chosen(self, handle) -> int | None:
        for i, lbl in self.episode_label.items():
            if lbl == handle.value:
                return i
        return None

    def _chosen_model(self) -> int | None:
        for i, lbl in self.model_label.items():
            if lbl == self.gui_model.value:
                return i
        return None

    # ---- loading ---------------------------------------------------------------------------------------

    def reload(self) -> None:
        """(Re)draw everything for the chosen episodes and model."""
        with self.lock:
            self.set_playing(False)
            ids = {"a": self._chosen(self.gui_a), "b": self._chosen(self.gui_b)}
            model_id = self._chosen_model()
            loaded: dict[str, data.EpisodeData] = {}
            with self.rt.sessions() as db:
                for key, eid in ids.items():
                    if eid is not None:
                        loaded[key] = data.load_episode(db, self.rt.blobs, eid, model_id)
                shapes = {ep.shape for ep in loaded.values()}
                width = max((s[1] for s in shapes), default=0)
                offsets = data.side_by_side_offsets(len(loaded), width)
                phantom_ids = {ep.phantom_id for ep in loaded.values()}
                phantom_data = {pid: data.load_phantom(db, self.rt.blobs, pid) for pid in phantom_ids}
                heat = {}
                if model_id is not None:
                    heat = {pid: data.td_heatmap(db, model_id, pid, ph.shape, HEATMAP_CELL_PX)
                            for pid, ph in phantom_data.items()}
                # an episode without a single TD error under the model would be silently grey: say why
                bare = next((ep.id for ep in loaded.values() if not np.isfinite(ep.td_error).any()), None)
                note = data.no_td_errors_note(db, bare) if bare is not None else ""
            values = [ep.td_error for ep in loaded.values()] + [h.mean[h.count > 0] for h in heat.values()]
            self.td_vmax = data.td_scale(np.concatenate(values)) if values else 1.0
            with self.client.atomic():  # the old episodes out, the new ones in, in one frame
                for s in self.shown.values():
                    self._remove(s)
                self.shown = {key: Shown(ep, key, off)
                              for (key, ep), off in zip(loaded.items(), offsets, strict=True)}
                for s in self.shown.values():
                    self._draw(s, phantom_data[s.ep.phantom_id], heat.get(s.ep.phantom_id))
            last = max((s.ep.length for s in self.shown.values()), default=0)
            self.gui_step.max = max(last, 1)
            legend = (f"TD colours: 0 (violet) … {self.td_vmax:.3g} and above (yellow); grey: none"
                      if model_id is not None else "No TD model chosen: trajectory grey")
            agree = [f"{s.key.upper()} {100 * s.ep.agreement:.0f} %" for s in self.shown.values()
                     if s.ep.agreement is not None]
            if agree:  # the model's greedy actions against the recorded ones (≠ in the table above)
                legend += "\n\nThe model's greedy action is the recorded one at: " + ", ".join(agree) + " of the steps"
            self.gui_legend.content = f"{legend}\n\n{note}" if note else legend
            self._frame_camera()
            if self.shown:
                self._set_plot_data()
            self.position = 0.0
            if self.gui_step.value != 0:
                self.gui_step.value = 0  # shows step 0 through the slider's callback
            else:
                self.show_step(0)

    def _remove(self, s: Shown) -> None:
        for handle in [*s.wire_nodes, *s.nodes.values()]:
            handle.remove()

    def _draw(self, s: Shown, ph: data.PhantomData, heat: data.Heatmap | None) -> None:
        scene, ep, root = self.client.scene, s.ep, f"/episode/{s.key}"

        def world(xy: np.ndarray, z: float) -> np.ndarray:  # z only orders the layers seen from above
            return data.to_world(xy, ep.shape, s.offset, z)

        def squares(name: str, xy: np.ndarray, z: float, colours, size_px: float = 1.0, visible: bool = True):
            return scene.add_point_cloud(f"{root}/{name}", world(xy, z), colours, point_size=size_px * data.PX,
                                         point_shape="square", point_shading="flat", visible=visible)

        s.nodes["phantom"] = squares("phantom", ph.vessel, -0.002, (70, 70, 70))
        if len(ph.centerline):
            seg = world(ph.centerline.reshape(-1, 2), 0.001).reshape(-1, 2, 3)
            s.nodes["centerline"] = scene.add_line_segments(f"{root}/centerline", seg, (150, 150, 150),
                                                            thickness=1.0, thickness_units="screen")
        if heat is not None and heat.count.any():
            centres, means = heat.cells()
            s.nodes["heatmap"] = squares("heatmap", centres, -0.001, data.td_colors(means, self.td_vmax),
                                         size_px=heat.cell, visible=self.gui_heat.value)
        if ep.length > 0:
            pts = world(ep.tip, 0.004)
            seg = np.stack([pts[:-1], pts[1:]], axis=1)  # (T, 2, 3): step t -> t+1, coloured by δ_t
            cols = np.repeat(data.td_colors(ep.td_error[:-1], self.td_vmax)[:, None, :], 2, axis=1)  # (T, 2, 3)
            s.nodes["trajectory"] = scene.add_line_segments(f"{root}/trajectory", seg, cols, thickness=4.0,
                                                            thickness_units="screen", visible=self.gui_traj.value)
        s.wire_nodes = [squares(f"step_{t}/wire", w, 0.003, (235, 235, 235), visible=False)
                        for t, w in enumerate(ep.wire)]
        s.nodes["tip"] = scene.add_icosphere(f"{root}/tip", radius=2.0 * data.PX, color=(255, 40, 40),
                                             position=tuple(world(ep.tip[:1], 0.006)[0]))
        top = world(np.array([[ep.shape[1] / 2, -2.0]]), 0.01)[0]  # centred above its phantom
        s.nodes["label"] = scene.add_label(f"{root}/label", f"{s.key.upper()}: {ep.label}", position=tuple(top),
                                           anchor="bottom-center")

    def _frame_camera(self) -> None:
        if not self.shown:
            return
        h = max(s.ep.shape[0] for s in self.shown.values())
        right = max(s.offset[0] + s.ep.shape[1] for s in self.shown.values())
        cx, cy = right / 2 * data.PX, h / 2 * data.PX
        dist = max(right, h) * data.PX * 0.9
        with self.client.atomic():  # from above, the image's top up (+y)
            self.client.camera.up_direction = (0.0, 1.0, 0.0)
            self.client.camera.position = (cx, cy, dist)
            self.client.camera.look_at = (cx, cy, 0.0)  # after position: setting it moves look_at along

    def _set_visible(self, name: str, visible: bool) -> None:
        with self.lock:
            for s in self.shown.values():
                handle = s.nodes.get(name)
                if handle is not None:
                    handle.visible = visible

    # ---- stepping --------------------------------------------------------------------------------------

    @property
    def last(self) -> int:
        return max((s.ep.length for s in self.shown.values()), default=0)

    def _on_slider(self) -> None:
        with self.lock:
            t = int(self.gui_step.value)
            if data.step_of(self.position, self.last) != t:
                self.position = float(t)
            self.show_step(t)

    def show_step(self, t: int) -> None:
        """Swap every episode's wire to step ``t`` (B holds its last step past its end), move the tips and
        the charts' markers — all in one atomic update."""
        with self.lock, self.client.atomic():
            for s in self.shown.values():
                ts = min(t, s.ep.length)
                if s.shown_step is not None and s.shown_step != ts:
                    s.wire_nodes[s.shown_step].visible = False
                s.wire_nodes[ts].visible = True
                s.shown_step = ts
                s.nodes["tip"].position = tuple(data.to_world(s.ep.tip[ts:ts + 1], s.ep.shape, s.offset, 0.006)[0])
            self._update_plots(t)
            self.gui_info.content = self._info(t)

    def _plot_data(self) -> dict[str, tuple[np.ndarray, ...]]:
        """Per chart: steps, then each shown episode's values (no NaN: see ``data.plot_values``) twice —
        once as the line, once for the marker series that draws only the current step's point."""
        n = self.last + 1
        out = {}
        for key, _ in PLOTS:
            arrays = [np.arange(n, dtype=np.float64)]
            for s in self.shown.values():
                v = data.plot_values(getattr(s.ep, key), n)
                arrays += [v, v]
            out[key] = tuple(arrays)
        return out

    def _plot_series(self, key: str, t: int) -> tuple[dict, ...]:
        series: list[dict] = [{"label": "step"}]
        for s in self.shown.values():
            c, name = COLOURS[s.key], s.key.upper()
            has = bool(np.isfinite(getattr(s.ep, key)).any())
            series += [{"label": name, "stroke": c, "width": 1.5, "show": has},
                       {"label": f"{name} at step", "stroke": c, "width": 0, "show": has,
                        "points": {"show": True, "size": 9, "fill": c, "filter": (min(t, s.ep.length),)}}]
        return tuple(series)

    def _set_plot_data(self) -> None:
        for key, arrays in self._plot_data().items():
            # an explicit x range: viser's chart keeps the placeholder's 0..1 when data come after it mounted
            self.plots[key].scales = {"x": {"time": False, "range": (0.0, float(max(self.last, 1)))}}
            self.plots[key].series = self._plot_series(key, 0)
            self.plots[key].data = arrays

    def _update_plots(self, t: int) -> None:
        """Move the markers: a series-options update only (the data stay as sent at load)."""
        if not self.shown:
            return
        for key, _ in PLOTS:
            self.plots[key].series = self._plot_series(key, t)

    def _info(self, t: int) -> str:
        rows = []
        for s in self.shown.values():
            ts, ep = min(t, s.ep.length), s.ep
            a = ep.action[ts]
            act = "—" if np.isnan(a) else ACTION_NAMES[int(a)]
            fmt = lambda v: "—" if np.isnan(v) else f"{v:.3g}"  # noqa: E731
            g = np.nan if ep.greedy is None else ep.greedy[ts]
            model = "—" if np.isnan(g) else ACTION_NAMES[int(g)] + ("" if np.isnan(a) or int(g) == int(a) else " ≠")
            rows.append(f"| {s.key.upper()} | {ts}/{ep.length} | {act} | {model} | {fmt(ep.reward[ts])} "
                        f"| {fmt(ep.torque[ts])} | {fmt(ep.td_error[ts])} |")
        if not rows:
            return "No episode chosen."
        return ("| | step | action | model's greedy | reward | torque | TD |\n|---|---|---|---|---|---|---|\n"
                + "\n".join(rows))

    def set_playing(self, playing: bool) -> None:
        with self.lock:
            if playing and data.step_of(self.position, self.last) >= self.last and not self.gui_loop.value:
                self.position = 0.0  # play again from the start
            self.playing = playing and self.last > 0
            self.gui_play.label = "Pause" if self.playing else "Play"
            self.gui_play.icon = viser.Icon.PLAYER_PAUSE if self.playing else viser.Icon.PLAYER_PLAY

    def tick(self, dt: float) -> None:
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


_SERVE_PATCH = threading.Lock()


@contextlib.contextmanager
def answering_challenges(key: bytes) -> Iterator[None]:
    """While a viser server starts inside: its websockets server answers the proxy's challenge header
    with ``proxy.prove(key, challenge)`` on every response (page, assets and the websocket upgrade).

    viser offers no hook for response headers, so this lends it a ``websockets.asyncio.server.serve``
    with ``process_response`` set — a private corner of viser 1.x (it calls that function by its module
    path); tests/backend/test_instances.py fails if an upgrade goes around it."""
    import websockets.asyncio.server as ws_server

    original = ws_server.serve

    def process_response(connection, request, response):
        challenge = request.headers.get(CHALLENGE_HEADER)
        if challenge:
            response.headers[PROOF_HEADER] = prove(key, challenge)
        return None  # the response, amended in place

    class ProvingServe(original):  # type: ignore[misc, valid-type]
        def __init__(self, *args, **kwargs):
            if kwargs.get("process_response") is not None:
                raise RuntimeError("viser now sets process_response itself: answering_challenges needs a look")
            super().__init__(*args, **{**kwargs, "process_response": process_response})

    with _SERVE_PATCH:
        ws_server.serve = ProvingServe
        try:
            yield
        finally:
            ws_server.serve = original


class ReplayViewer:
    """The viser server and its tabs; a player thread advances the tabs that play. It proves itself to
    the service's proxy with ``key`` (default: ``proxy.instance_key`` of the runtime's settings)."""

    def __init__(self, rt: Runtime, host: str = "127.0.0.1", port: int = 8081, verbose: bool = False,
                 key: bytes | None = None):
        self.rt = rt
        with answering_challenges(instance_key(rt.settings) if key is None else key):
            self.server = viser.ViserServer(host=host, port=port, label="casog replay", verbose=verbose)
        if port != 0 and self.server.get_port() != port:  # viser moves to the next free port by itself
            self.server.stop()
            raise OSError(f"port {port} is in use: the replay viewer needs exactly the port the service proxies to")
        self.sessions: dict[int, Session] = {}
        self._stop = threading.Event()
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        self._player = threading.Thread(target=self._play, name="viewer-player", daemon=True)
        self._player.start()

    @property
    def port(self) -> int:
        return self.server.get_port()

    def _connect(self, client: viser.ClientHandle) -> None:
        try:
            self.sessions[client.client_id] = Session(self, client, connection_query(self.server, client))
        except Exception:
            log.exception("viewer: could not set up client %s", client.client_id)
            client.gui.add_markdown("**The viewer could not load this view** (see the viewer's log).")

    def _disconnect(self, client: viser.ClientHandle) -> None:
        self.sessions.pop(client.client_id, None)

    def _play(self) -> None:
        last = time.monotonic()
        while not self._stop.wait(TICK_S):
            now = time.monotonic()
            for s in list(self.sessions.values()):
                try:
                    s.tick(now - last)
                except Exception:  # a tab that went away mid-tick
                    log.debug("viewer tick failed", exc_info=True)
            last = now

    def stop(self) -> None:
        self._stop.set()
        self.server.stop()


def run(rt: Runtime, host: str, port: int) -> None:
    """Serve until SIGINT/SIGTERM."""
    import signal

    viewer = ReplayViewer(rt, host, port, verbose=False)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    log.info("replay viewer on http://%s:%d", host, viewer.port)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        viewer.stop()
