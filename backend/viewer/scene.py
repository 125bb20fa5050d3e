"""One tab's 3-D scene: per shown episode (``/episode/a/…``, ``/episode/b/…`` beside it) the phantom (vessel
pixels, centerline), the dataset-wide mean TD error by tip position as a heatmap under it, the trajectory
coloured by the per-step TD error, the guidewire of every step (one hidden node per step,
``/episode/a/step_12/wire``), the tip and a label — seen from above with the camera image's top up.

What is drawn comes from ``backend.viewer.data``; this module only puts it into viser's scene.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import viser

from backend.viewer import data


@dataclass
class Shown:
    """One episode on screen: its data and where it sits."""

    ep: data.EpisodeData
    key: str  # "a" | "b"
    offset: tuple[float, float]
    nodes: dict = field(default_factory=dict)  # phantom, centerline, heatmap, trajectory, tip, label handles
    wire_nodes: list = field(default_factory=list)  # one hidden point cloud per step
    shown_step: int | None = None


class Scene:
    """The episodes of one tab (``shown``, by key ``a``/``b``) in its client's scene."""

    def __init__(self, client: viser.ClientHandle):
        self.client = client
        self.shown: dict[str, Shown] = {}

    @property
    def last(self) -> int:
        """The last step of the longer episode shown (0 with none)."""
        return max((s.ep.length for s in self.shown.values()), default=0)

    def replace(self, loaded: dict[str, data.EpisodeData], phantoms: dict[str, data.PhantomData],
                heat: dict[str, data.Heatmap], td_vmax: float, heat_visible: bool, traj_visible: bool) -> None:
        """The old episodes out, ``loaded`` in side by side (``phantoms`` and ``heat`` by phantom id), in one
        frame; then the camera frames them."""
        width = max((ep.shape[1] for ep in loaded.values()), default=0)
        offsets = data.side_by_side_offsets(len(loaded), width)
        with self.client.atomic():
            for s in self.shown.values():
                for handle in [*s.wire_nodes, *s.nodes.values()]:
                    handle.remove()
            self.shown = {key: Shown(ep, key, off) for (key, ep), off in zip(loaded.items(), offsets, strict=True)}
            for s in self.shown.values():
                self._draw(s, phantoms[s.ep.phantom_id], heat.get(s.ep.phantom_id), td_vmax, heat_visible,
                           traj_visible)
        self._frame_camera()

    def _draw(self, s: Shown, ph: data.PhantomData, heat: data.Heatmap | None, td_vmax: float,
              heat_visible: bool, traj_visible: bool) -> None:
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
            s.nodes["heatmap"] = squares("heatmap", centres, -0.001, data.td_colors(means, td_vmax),
                                         size_px=heat.cell, visible=heat_visible)
        if ep.length > 0:
            pts = world(ep.tip, 0.004)
            seg = np.stack([pts[:-1], pts[1:]], axis=1)  # (T, 2, 3): step t -> t+1, coloured by δ_t
            cols = np.repeat(data.td_colors(ep.td_error[:-1], td_vmax)[:, None, :], 2, axis=1)  # (T, 2, 3)
            s.nodes["trajectory"] = scene.add_line_segments(f"{root}/trajectory", seg, cols, thickness=4.0,
                                                            thickness_units="screen", visible=traj_visible)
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

    def set_visible(self, name: str, visible: bool) -> None:
        """Show or hide one layer (``heatmap``, ``trajectory``) of every shown episode."""
        for s in self.shown.values():
            handle = s.nodes.get(name)
            if handle is not None:
                handle.visible = visible

    def show_step(self, t: int) -> None:
        """Swap every episode's wire to step ``t`` (B holds its last step past its end) and move the tips
        (inside the caller's atomic update)."""
        for s in self.shown.values():
            ts = min(t, s.ep.length)
            if s.shown_step is not None and s.shown_step != ts:
                s.wire_nodes[s.shown_step].visible = False
            s.wire_nodes[ts].visible = True
            s.shown_step = ts
            s.nodes["tip"].position = tuple(data.to_world(s.ep.tip[ts:ts + 1], s.ep.shape, s.offset, 0.006)[0])
