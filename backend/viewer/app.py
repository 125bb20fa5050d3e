"""The replay viewer process: one viser server per deployment (``casog viewer``), one ``Session`` per tab.

Each browser tab chooses episode A (and optionally B, drawn beside it, e.g. a volunteer's and the policy's
delivery from the same start) and the model whose TD errors colour it; ``Session`` wires that GUI and
reloads, composing what it loaded into the tab's ``scene.Scene`` (phantom, heatmap, trajectory, wires, tip),
its ``charts.Charts`` (time series, step table) and its ``playback.Playback`` (step slider, play/pause,
speed, loop), which drives both episodes.

Everything shown is computed by ``backend.viewer.data``; these modules only put it on screen (what a user
named, through ``data.plain`` where it is markdown). viser has no authentication: the server lets in only
requests that carry the service proxy's proof (``identity.answering_challenges``); people reach it through
the service's ``/viewer/`` proxy.
"""

from __future__ import annotations

import logging
import threading
import time
from urllib.parse import parse_qsl, urlsplit

import numpy as np
import viser

from backend.errors import NotFound
from backend.runtime import Runtime
from backend.security import host_name
from backend.settings import WILDCARD_HOSTS
from backend.viewer import data
from backend.viewer.charts import Charts, step_table
from backend.viewer.identity import answering_challenges, instance_key, viewer_host_names
from backend.viewer.paths import query_preselect
from backend.viewer.playback import TICK_S, Playback
from backend.viewer.scene import Scene

log = logging.getLogger("casog.viewer")

NONE = "(none)"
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
    return query_preselect(dict(parse_qsl(urlsplit(path).query)))


class Session:
    """What one browser tab sees and controls: the episode and model choices, the layers, and the
    reload that composes the scene, the charts and the playback from them."""

    def __init__(self, viewer: ReplayViewer, client: viser.ClientHandle, query: dict[str, int]):
        self.viewer, self.client, self.rt = viewer, client, viewer.rt
        self.lock = threading.RLock()
        self.scene = Scene(client)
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
        labels = [self.episode_label[i] for i in sorted(self.episode_label)]
        opts = labels or [NONE]
        with gui.add_folder("Episodes"):
            self.gui_a = gui.add_dropdown("Episode A", opts, initial_value=self.episode_label.get(want_a, opts[-1]))
            self.gui_b = gui.add_dropdown("Episode B (beside A)", [NONE, *labels],
                                          initial_value=self.episode_label.get(want_b, NONE))
            model_opts = [NONE, *(self.model_label[i] for i in sorted(self.model_label))]
            self.gui_model = gui.add_dropdown("TD model", model_opts,
                                              initial_value=self.model_label.get(model, NONE))
            self.gui_refresh = gui.add_button("Refresh lists", icon=viser.Icon.REFRESH,
                                              hint="episodes and models stored since this tab opened")
        with gui.add_folder("Playback"):
            self.playback = Playback(gui, self.lock, self.show_step)
            self.gui_info = gui.add_markdown("")
        with gui.add_folder("Layers"):
            self.gui_heat = gui.add_checkbox("Dataset TD by tip", initial_value=True)
            self.gui_traj = gui.add_checkbox("TD along trajectory", initial_value=True)
            self.gui_legend = gui.add_markdown("")
        with gui.add_folder("Time series"):
            self.charts = Charts(gui)

        for handle in (self.gui_a, self.gui_b, self.gui_model):
            handle.on_update(lambda _: self.reload())
        self.gui_refresh.on_click(lambda _: self.refresh_lists())
        self.gui_heat.on_update(lambda _: self._set_visible("heatmap", self.gui_heat.value))
        self.gui_traj.on_update(lambda _: self._set_visible("trajectory", self.gui_traj.value))

    def refresh_lists(self) -> None:
        """Re-read the episodes and models stored since the tab opened (what is chosen stays)."""
        with self.lock, self.rt.sessions() as db:
            episodes, models_ = data.episode_choices(db), data.model_choices(db)
        with self.lock:
            self.episode_label.update(episodes)
            self.model_label.update(models_)
            labels = [self.episode_label[i] for i in sorted(self.episode_label)]
            self.gui_a.options = labels or [NONE]
            self.gui_b.options = [NONE, *labels]  # once: Mantine refuses a list that names an option twice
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

    def _set_visible(self, name: str, visible: bool) -> None:
        with self.lock:
            self.scene.set_visible(name, visible)

    # ---- loading ---------------------------------------------------------------------------------------

    def reload(self) -> None:
        """(Re)draw everything for the chosen episodes and model."""
        with self.lock:
            self.playback.set_playing(False)
            ids = {"a": self._chosen(self.gui_a), "b": self._chosen(self.gui_b)}
            model_id = self._chosen_model()
            loaded: dict[str, data.EpisodeData] = {}
            with self.rt.sessions() as db:
                for key, eid in ids.items():
                    if eid is not None:
                        loaded[key] = data.load_episode(db, self.rt.blobs, eid, model_id)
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
            self.scene.replace(loaded, phantom_data, heat, self.td_vmax, self.gui_heat.value, self.gui_traj.value)
            legend = (f"TD colours: 0 (violet) … {self.td_vmax:.3g} and above (yellow); grey: none"
                      if model_id is not None else "No TD model chosen: trajectory grey")
            agree = [f"{s.key.upper()} {100 * s.ep.agreement:.0f} %" for s in self.scene.shown.values()
                     if s.ep.agreement is not None]
            if agree:  # the model's greedy actions against the recorded ones (≠ in the step table)
                legend += "\n\nThe model's greedy action is the recorded one at: " + ", ".join(agree) + " of the steps"
            self.gui_legend.content = f"{legend}\n\n{note}" if note else legend
            if self.scene.shown:
                self.charts.set_data(self.scene.shown.values(), self.scene.last)
            self.playback.rewind(self.scene.last)

    def show_step(self, t: int) -> None:
        """Step ``t`` everywhere — the scene's wires and tips, the charts' markers, the step table — in one
        atomic update."""
        with self.lock, self.client.atomic():
            self.scene.show_step(t)
            self.charts.mark(self.scene.shown.values(), t)
            self.gui_info.content = step_table(self.scene.shown.values(), t)


class ReplayViewer:
    """The viser server and its tabs; a player thread advances the tabs that play. It lets in only the
    requests of the service's proxy and proves itself to it with ``key`` (default:
    ``identity.instance_key`` of the runtime's settings): ``identity.answering_challenges``."""

    def __init__(self, rt: Runtime, host: str = "127.0.0.1", port: int = 8081, verbose: bool = False,
                 key: bytes | None = None):
        self.rt = rt
        key = instance_key(rt.settings) if key is None else key
        hosts = viewer_host_names(rt.settings) | ({host_name(host)} if host.strip("[]") not in WILDCARD_HOSTS else set())
        with answering_challenges(key, hosts):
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
                    s.playback.tick(now - last)
                except Exception:  # a tab that went away mid-tick
                    log.debug("viewer tick failed", exc_info=True)
            last = now

    def stop(self) -> None:
        self._stop.set()
        self.server.stop()


STOP_GRACE_S = 5.0
"""After its stop signal the viewer process exits within this, whether viser's shutdown finishes or not
(a tab's websocket can hold it); ``backend.viewer.process.stop`` kills it a few seconds later still."""


def _exit_hard_after(seconds: float, code: int) -> None:
    """From now on the process ends within ``seconds``, however its shutdown goes (a daemon thread still
    runs while the interpreter waits for other threads at exit)."""
    import os

    def watchdog() -> None:
        time.sleep(seconds)
        log.error("the replay viewer did not stop within %.0f s of its stop signal: exiting now", seconds)
        logging.shutdown()
        os._exit(code)

    threading.Thread(target=watchdog, name="viewer-exit-watchdog", daemon=True).start()


def run(rt: Runtime, host: str, port: int, parent_pid: int | None = None) -> None:
    """Serve until SIGTERM, SIGINT or SIGHUP — or until ``parent_pid`` is no longer this process's parent
    (``casog serve`` that started it is gone). A second signal ends the process at once; either way it
    is gone within ``STOP_GRACE_S`` (``backend.viewer.process`` says why this matters)."""
    import os
    import signal

    stop = threading.Event()

    def on_signal(signum, _frame) -> None:
        if stop.is_set():  # asked twice: no more waiting
            os._exit(128 + signum)
        stop.set()

    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, on_signal)  # before viser starts: a signal during its start is kept too
    viewer = ReplayViewer(rt, host, port, verbose=False)
    log.info("replay viewer on http://%s:%d", host, viewer.port)
    try:
        while not stop.wait(0.5):
            if parent_pid is not None and os.getppid() != parent_pid:
                log.warning("the process that started the replay viewer (pid %d) is gone: stopping", parent_pid)
                break
    finally:
        _exit_hard_after(STOP_GRACE_S, 1)
        viewer.stop()
