"""The vessel phantom: a planar vessel tree held as a centerline graph with radii.

The guidewire moves on the centerline graph (nodes about 1 px apart), rooted at the outset. The
vessel mask is what the camera sees; the reward's distances come from Dijkstra over the vessel
pixels, as in the paper ("The distance of each point to the target is calculated by the Dijkstra
algorithm"). Three ways to get one:

- :meth:`Phantom.default` — a fixed tree like the paper's Fig. 1: outset at the inlet (bottom edge),
  the target several bifurcations away, a triple bifurcation at about five sixths of the correct
  path, dead-end side branches and branches with open outlets at the model's edge.
- :meth:`Phantom.generate` — random trees of the same kind.
- :meth:`Phantom.from_mask` — a lab's own binary vessel-mask image, by skeletonization.

This module holds the data class and its constructors; the pixel graph, Dijkstra and the centerline
tree are in ``casog.sim.centerline``, the ``.json`` + ``.png`` files in ``casog.sim.phantom_io`` and the
random layouts in ``casog.sim.phantom_random``.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path

import numpy as np

from casog.sim.centerline import (
    Tree,
    pixel_dijkstra,
    pixel_graph,
    pixel_shortest_path,
    prune_spurs,
    rasterize,
)
from casog.sim.errors import PhantomError  # what every constructor raises, imported from here
from casog.sim.phantom_io import read_files, read_mask, write_files
from casog.sim.phantom_random import random_tree

IMAGE_SIZE = 140  # px; the model is 15 x 15 cm, about 1.07 mm/px
MM_PER_PX = 150.0 / IMAGE_SIZE
MIN_PATH_PX = 25.0
"""Shortest correct path a phantom may have: past the start (10–15 px in) and the success radius (5 px),
so that a delivery has at least a few steps to make. Shorter is degenerate (:meth:`Phantom.check`)."""
MIN_TARGET_BIFURCATIONS = 2
"""A target other than a phantom's own must lie at least this many bifurcations from the inlet."""
TARGET_BACK_PX = 6.0
"""A vessel end offered as a target (:meth:`Phantom.target_candidates`) sits this far back from the end, so
that the tip reaches the success radius (5 px) before it meets the dead end or leaves the model."""


@dataclass
class Phantom:
    """A vessel tree. Coordinates are pixels, (x, y) with y pointing down the image."""

    id: str
    nodes: np.ndarray  # (N, 2) float32 centerline points (x, y), about 1 px apart
    edges: np.ndarray  # (E, 2) int64 undirected centerline edges
    radius: np.ndarray  # (N,) float32 vessel radius at each node (px)
    outset_node: int
    target_node: int
    vessel_mask: np.ndarray = field(repr=False)  # (H, W) bool
    name: str = ""

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_polylines(
        cls,
        pid: str,
        polylines: list[tuple[list[tuple[float, float]], float]],
        outset: tuple[float, float],
        target: tuple[float, float],
        shape: tuple[int, int] = (IMAGE_SIZE, IMAGE_SIZE),
        name: str = "",
    ) -> Phantom:
        """Build from vessel polylines ``(points, radius)``; polylines join where they share a point."""
        nodes: list[tuple[float, float]] = []
        radius: list[float] = []
        edges: list[tuple[int, int]] = []
        index: dict[tuple[int, int], int] = {}

        def node_at(p: tuple[float, float], r: float) -> int:
            key = (round(p[0] * 8), round(p[1] * 8))  # shared junction points merge
            if key not in index:
                index[key] = len(nodes)
                nodes.append((float(p[0]), float(p[1])))
                radius.append(r)
            return index[key]

        for points, r in polylines:
            prev = node_at(points[0], r)
            for a, b in zip(points[:-1], points[1:], strict=True):
                n = max(1, math.ceil(math.dist(a, b)))
                for k in range(1, n + 1):
                    s = k / n
                    q = (a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1]))
                    cur = node_at(q, r) if k == n else _fresh(nodes, radius, q, r)
                    edges.append((prev, cur))
                    prev = cur
        nodes_a = np.asarray(nodes, dtype=np.float32)
        rad = np.asarray(radius, dtype=np.float32)
        mask = rasterize(nodes_a, rad, shape)
        return cls(
            pid,
            nodes_a,
            np.asarray(edges, dtype=np.int64),
            rad,
            _nearest_node(nodes_a, outset),
            _nearest_node(nodes_a, target),
            mask,
            name,
        )

    @classmethod
    def default(cls) -> Phantom:
        """The shipped phantom, laid out like the paper's Fig. 1 (see ``docs/simulator.md``)."""
        main, side, small = 2.4, 2.0, 1.6  # radii: vessels 5, 4 and 3 px wide
        b1, b2, b3, b4 = (70.0, 118.0), (80.0, 93.0), (72.0, 66.0), (59.0, 41.0)
        polylines = [
            # correct path: inlet -> B1 -> B2 -> B3 -> triple bifurcation B4 -> target
            ([(70.0, 139.5), b1], main),
            ([b1, (79.0, 110.0), (85.0, 102.0), b2], main),
            ([b2, (76.0, 84.0), (79.0, 76.0), b3], main),
            ([b3, (66.0, 55.0), b4], side),
            # B4, the triple bifurcation: the target branch turns 40 deg left and ends a little
            # past the target; straight on is a dead end; 55 deg right runs to the top edge
            ([b4, (49.8, 37.0), (39.0, 32.6), (28.0, 29.0)], small),
            ([b4, (54.6, 29.8), (52.5, 20.0)], small),
            ([b4, (64.7, 30.4), (71.0, 20.0), (77.0, 10.0), (80.0, -0.5)], small),
            # B1 left: long branch to an open outlet at the left edge
            ([b1, (52.0, 112.0), (30.0, 110.0), (12.0, 104.0), (-0.5, 101.0)], side),
            # B2 right: dead end
            ([b2, (84.5, 82.0), (91.0, 74.0), (96.0, 66.0)], side),
            # B3 right: branch to an open outlet at the right edge
            ([b3, (76.5, 55.0), (88.0, 47.0), (104.0, 42.0), (139.5, 38.0)], side),
        ]
        return cls.from_polylines(
            "default",
            polylines,
            outset=(70.0, 139.5),
            target=(33.5, 30.8),
            name="default (paper Fig. 1 layout)",
        )

    @classmethod
    def generate(cls, seed: int, min_path: float = 110.0, max_path: float = 170.0) -> Phantom:
        """A random vessel tree of the default's kind: an inlet on the bottom edge, 3-5 bifurcations
        on the way to the target (the last one a triple), dead ends and open outlets; id
        ``generated-<seed>``. The same seed gives the same phantom. Every returned phantom passes
        :meth:`check`; a seed for which none is found in 200 layouts raises :class:`PhantomError` (a
        ``ValueError``), as does a seed that is not a non-negative integer."""
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise PhantomError(f"a phantom seed must be a non-negative integer, not {seed!r}")
        rng = np.random.default_rng(int(seed))
        for _attempt in range(200):
            ph = random_tree(cls, rng, f"generated-{int(seed)}", IMAGE_SIZE)
            if ph is None or not min_path <= ph.correct_path_length <= max_path:
                continue
            try:
                ph.check()
            except PhantomError:
                continue
            return ph
        raise PhantomError(f"could not generate a phantom for seed {seed}")

    @classmethod
    def from_mask(
        cls,
        png_path: str | os.PathLike,
        outset: tuple[float, float],
        target: tuple[float, float],
        pid: str | None = None,
    ) -> Phantom:
        """A phantom from a binary vessel-mask image (non-zero = vessel), by skeletonization.

        The skeleton's pixels become the centerline nodes (8-connected), radii come from the distance
        transform; spurs shorter than 4 px are pruned; loops are cut by the shortest-path tree from the
        outset. Raises :class:`PhantomError` when the outset or target is not inside a vessel, or they are
        not connected through the vessels.
        """
        from skimage.morphology import skeletonize

        mask = read_mask(png_path)
        if mask is None:
            raise PhantomError(f"{png_path}: not a readable image")
        h, w = mask.shape
        for label, (x, y) in (("outset", outset), ("target", target)):
            xi, yi = round(x), round(y)
            if not (0 <= xi < w and 0 <= yi < h) or not mask[yi, xi]:
                raise PhantomError(f"{label} {(x, y)} is not inside a vessel of {png_path}")
        from scipy import ndimage  # here: scipy.ndimage costs every process that imports phantoms 0.35 s

        lab, _ = ndimage.label(mask, structure=np.ones((3, 3)))
        if lab[round(outset[1]), round(outset[0])] != lab[round(target[1]), round(target[0])]:
            raise PhantomError(f"outset {outset} and target {target} are not connected by vessels")
        comp = lab == lab[round(outset[1]), round(outset[0])]
        skel = prune_spurs(skeletonize(comp), 4)
        graph, _, xs, ys = pixel_graph(skel)  # skeleton pixels as nodes, 8-neighbours as edges
        nodes = np.stack([xs, ys], axis=1).astype(np.float32)
        coo = graph.tocoo()
        edges = np.stack([coo.row, coo.col], axis=1)
        edt = ndimage.distance_transform_edt(comp)
        radius = np.maximum(edt[ys, xs] - 0.5, 1.0).astype(np.float32)
        stem = Path(png_path).stem
        return cls(
            pid or f"mask-{stem}",
            nodes,
            edges.astype(np.int64),
            radius,
            _nearest_node(nodes, outset),
            _nearest_node(nodes, target),
            comp,
            name=stem,
        )

    # ------------------------------------------------------------------ targets and validity
    def check(self) -> Phantom:
        """Raise :class:`PhantomError` on degenerate geometry (what a registry must refuse): non-finite or
        out-of-image nodes, non-positive radii, an outset or target node outside the mask, outset and
        target unconnected or closer along the vessels than :data:`MIN_PATH_PX`. Returns ``self``."""
        h, w = self.shape
        if len(self.nodes) < 2 or len(self.edges) < 1:
            raise PhantomError("a phantom needs at least two centerline nodes and one edge")
        if not np.isfinite(self.nodes).all() or not np.isfinite(self.radius).all():
            raise PhantomError("centerline nodes and radii must be finite")
        x, y = self.nodes[:, 0], self.nodes[:, 1]
        if x.min() < -1 or y.min() < -1 or x.max() > w or y.max() > h:
            raise PhantomError(f"centerline nodes must lie inside the {w}x{h} image")
        if (self.radius <= 0).any():
            raise PhantomError("vessel radii must be positive")
        for label, node in (("outset", self.outset_node), ("target", self.target_node)):
            xi = min(max(round(float(self.nodes[node, 0])), 0), w - 1)
            yi = min(max(round(float(self.nodes[node, 1])), 0), h - 1)
            if not self.vessel_mask[yi, xi]:
                raise PhantomError(f"the {label} node {node} is not inside the vessel mask")
        length = self.correct_path_length  # builds the tree: raises when outset and target are unconnected
        if not math.isfinite(length) or length < MIN_PATH_PX:
            raise PhantomError(f"the correct path is {length:.1f} px long; a delivery needs at least "
                               f"{MIN_PATH_PX:.0f} px from the outset to the target")
        if not np.isfinite(self.distance_map.flat[self.tree.pixel[self.outset_node]]):
            raise PhantomError("the target cannot be reached from the outset through the vessel mask")
        return self

    def with_target(self, target: int | tuple[float, float] | list[float]) -> Phantom:
        """The same vessels with another target: a node index, or an (x, y) point (its nearest node).
        The tree's correct path, the reward's Dijkstra map and the success test follow the new target;
        the id stays (the target is an episode's, not the phantom's). Raises :class:`PhantomError` when
        the target is out of range or the result is degenerate (:meth:`check`)."""
        if isinstance(target, (int, np.integer)) and not isinstance(target, bool):
            node = int(target)
            if not 0 <= node < len(self.nodes):
                raise PhantomError(f"target node {node} out of range (0 to {len(self.nodes) - 1})")
        else:
            xy = tuple(float(v) for v in target)
            if len(xy) != 2 or not all(math.isfinite(v) for v in xy):
                raise PhantomError(f"a target is a node index or an (x, y) point, not {target!r}")
            node = _nearest_node(self.nodes, xy)
        if node == self.target_node:
            return self
        return replace(self, target_node=node).check()

    def target_candidates(self, min_bifurcations: int = MIN_TARGET_BIFURCATIONS) -> list[int]:
        """Target nodes other phantoms' deliveries may be sent to: each vessel end (a dead end or an open
        outlet), :data:`TARGET_BACK_PX` back from the end, with at least ``min_bifurcations``
        bifurcations on its path from the outset and a path of at least :data:`MIN_PATH_PX`; sorted by
        node index. The phantom's own target need not be among them."""
        t = self.tree
        out = []
        for leaf in range(len(self.nodes)):
            if t.children[leaf] or t.parent[leaf] < 0:
                continue
            node = leaf
            while t.parent[node] >= 0 and t.depth[leaf] - t.depth[node] < TARGET_BACK_PX:
                node = int(t.parent[node])
            if t.depth[node] < MIN_PATH_PX or self.bifurcations_to(node) < min_bifurcations:
                continue
            out.append(node)
        return sorted(set(out))

    def bifurcation_ahead(self, node: int) -> tuple[int, str]:
        """Where a delivery whose tip is at ``node`` stands on the way: (index into
        :meth:`bifurcations_on_path` of the first bifurcation not yet passed, its kind "two-way" or
        "triple"), measured from the tip's nearest on-path ancestor (a tip in a wrong branch is at the
        bifurcation it took wrongly); (number of bifurcations, "past the last") beyond the last one."""
        t = self.tree
        while not t.on_path[node] and t.parent[node] >= 0:
            node = int(t.parent[node])
        bifs = self.bifurcations_on_path()
        for i, b in enumerate(bifs):
            if t.depth[b] >= t.depth[node] - 0.5:
                return i, "triple" if len(t.children[b]) >= 3 else "two-way"
        return len(bifs), "past the last"

    def bifurcations_to(self, node: int) -> int:
        """How many branching nodes (two or more children) lie on the tree path from the outset to
        ``node``, ``node`` itself excluded."""
        t = self.tree
        count, v = 0, int(t.parent[node])
        while v >= 0:
            count += len(t.children[v]) >= 2
            v = int(t.parent[v])
        return count

    # ------------------------------------------------------------------ serialisation
    def to_json(self) -> dict:
        return {
            "id": self.id,
            "name": self.name,
            "shape": list(self.shape),
            "nodes": np.round(self.nodes.astype(float), 3).tolist(),
            "edges": self.edges.tolist(),
            "radius": np.round(self.radius.astype(float), 3).tolist(),
            "outset_node": int(self.outset_node),
            "target_node": int(self.target_node),
        }

    @classmethod
    def from_json(cls, d: dict, vessel_mask: np.ndarray | None = None) -> Phantom:
        nodes = np.asarray(d["nodes"], dtype=np.float32).reshape(-1, 2)
        radius = np.asarray(d["radius"], dtype=np.float32)
        edges = np.asarray(d["edges"], dtype=np.int64).reshape(-1, 2)
        shape = tuple(int(s) for s in d["shape"])
        if vessel_mask is None:
            vessel_mask = rasterize(nodes, radius, shape)
        if vessel_mask.shape != shape:
            raise PhantomError(f"vessel mask shape {vessel_mask.shape} differs from {shape}")
        n = len(nodes)
        if len(radius) != n or (edges.size and (edges.min() < 0 or edges.max() >= n)):
            raise PhantomError("inconsistent phantom graph (radius or edge indices)")
        if not (0 <= d["outset_node"] < n and 0 <= d["target_node"] < n):
            raise PhantomError("outset_node/target_node out of range")
        return cls(
            str(d["id"]),
            nodes,
            edges,
            radius,
            int(d["outset_node"]),
            int(d["target_node"]),
            vessel_mask.astype(bool),
            str(d.get("name", "")),
        )

    def save(self, folder: str | os.PathLike) -> Path:
        """Write ``<folder>/<id>.json`` (graph) and ``<folder>/<id>.png`` (vessel mask), atomically."""
        return write_files(folder, self.id, self.to_json(), self.vessel_mask)

    @classmethod
    def load(cls, json_path: str | os.PathLike) -> Phantom:
        return cls.from_json(*read_files(json_path))

    # ------------------------------------------------------------------ derived geometry
    @property
    def shape(self) -> tuple[int, int]:
        return int(self.vessel_mask.shape[0]), int(self.vessel_mask.shape[1])

    @property
    def outset(self) -> tuple[float, float]:
        return tuple(float(v) for v in self.nodes[self.outset_node])  # type: ignore[return-value]

    @property
    def target(self) -> tuple[float, float]:
        return tuple(float(v) for v in self.nodes[self.target_node])  # type: ignore[return-value]

    @cached_property
    def tree(self) -> Tree:
        return Tree.build(self)

    @cached_property
    def distance_map(self) -> np.ndarray:
        """(H, W) float32: Dijkstra distance (px, 8-connected) to the target over vessel pixels; inf elsewhere."""
        return pixel_dijkstra(self.vessel_mask, self.target)

    @cached_property
    def node_distance(self) -> list[float]:
        """(N,) the Dijkstra distance of each centerline node's pixel to the target, as a list (the
        per-step reward reads one at a time)."""
        return self.distance_map.reshape(-1)[self.tree.pixel].tolist()

    @cached_property
    def correct_path_pixels(self) -> np.ndarray:
        """(K, 2) int (x, y): the shortest vessel-pixel path from the outset to the target."""
        return pixel_shortest_path(self.vessel_mask, self.outset, self.target)

    @property
    def correct_path_length(self) -> float:
        return float(self.tree.depth[self.target_node])

    def bifurcations_on_path(self) -> list[int]:
        """Nodes on the correct path with two or more children, from outset to target."""
        t = self.tree
        return [int(n) for n in t.correct_path if len(t.children[n]) >= 2]

    def near_bifurcation(self, points: np.ndarray, radius: float) -> np.ndarray:
        """(N,) bool: which of the (N, 2) x, y points lie within ``radius`` px of a bifurcation on the
        correct path (the states where a volunteer chooses a branch)."""
        nodes = self.nodes[self.bifurcations_on_path()]  # (K, 2) x, y
        points = np.asarray(points, dtype=np.float32).reshape(-1, 2)
        if len(nodes) == 0:
            return np.zeros(len(points), dtype=bool)
        return np.linalg.norm(points[:, None, :] - nodes[None], axis=-1).min(1) <= radius


def _fresh(nodes: list, radius: list, q: tuple[float, float], r: float) -> int:
    nodes.append((float(q[0]), float(q[1])))
    radius.append(r)
    return len(nodes) - 1


def _nearest_node(nodes: np.ndarray, p: tuple[float, float]) -> int:
    return int(np.argmin(((nodes - np.asarray(p, dtype=np.float32)) ** 2).sum(1)))
