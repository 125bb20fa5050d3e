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
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
from scipy import ndimage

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
        on the way to the target (the last one a triple), dead ends and open outlets."""
        rng = np.random.default_rng(seed)
        for _attempt in range(200):
            ph = random_tree(cls, rng, f"generated-{seed}", IMAGE_SIZE)
            if ph is not None and min_path <= ph.correct_path_length <= max_path:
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
