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
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

IMAGE_SIZE = 140  # px; the model is 15 x 15 cm, about 1.07 mm/px
MM_PER_PX = 150.0 / IMAGE_SIZE
HEADING_LOOKBACK = 4  # nodes behind the tip that define the shaft's local direction


class PhantomError(ValueError):
    """A phantom that cannot be built: outset/target outside a vessel, not connected, ..."""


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
            ph = _random_tree(rng, f"generated-{seed}")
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
        import cv2
        from skimage.morphology import skeletonize

        img = cv2.imread(str(png_path), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise PhantomError(f"{png_path}: not a readable image")
        mask = img > 127
        h, w = mask.shape
        for label, (x, y) in (("outset", outset), ("target", target)):
            xi, yi = round(x), round(y)
            if not (0 <= xi < w and 0 <= yi < h) or not mask[yi, xi]:
                raise PhantomError(f"{label} {(x, y)} is not inside a vessel of {png_path}")
        lab, _ = ndimage.label(mask, structure=np.ones((3, 3)))
        if lab[round(outset[1]), round(outset[0])] != lab[round(target[1]), round(target[0])]:
            raise PhantomError(f"outset {outset} and target {target} are not connected by vessels")
        comp = lab == lab[round(outset[1]), round(outset[0])]
        skel = _prune_spurs(skeletonize(comp), 4)
        graph, _, xs, ys = _pixel_graph(skel)  # skeleton pixels as nodes, 8-neighbours as edges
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
        import cv2

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        js, png = folder / f"{self.id}.json", folder / f"{self.id}.png"
        tmp_png = folder / f".{self.id}.png.tmp.png"
        cv2.imwrite(str(tmp_png), self.vessel_mask.astype(np.uint8) * 255)
        os.replace(tmp_png, png)
        tmp = folder / f".{self.id}.json.tmp"
        tmp.write_text(json.dumps(self.to_json()))
        os.replace(tmp, js)
        return js

    @classmethod
    def load(cls, json_path: str | os.PathLike) -> Phantom:
        import cv2

        json_path = Path(json_path)
        try:
            d = json.loads(json_path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise PhantomError(f"{json_path}: unreadable phantom ({e})") from None
        png = json_path.with_suffix(".png")
        mask = None
        if png.exists():
            img = cv2.imread(str(png), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise PhantomError(f"{png}: unreadable vessel mask")
            mask = img > 127
        return cls.from_json(d, mask)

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


def _fresh(nodes: list, radius: list, q: tuple[float, float], r: float) -> int:
    nodes.append((float(q[0]), float(q[1])))
    radius.append(r)
    return len(nodes) - 1


def _nearest_node(nodes: np.ndarray, p: tuple[float, float]) -> int:
    return int(np.argmin(((nodes - np.asarray(p, dtype=np.float32)) ** 2).sum(1)))


def rasterize(nodes: np.ndarray, radius: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Vessel mask: pixels whose centre lies within the local radius of a centerline node."""
    h, w = shape
    mask = np.zeros(shape, dtype=bool)
    for (x, y), r in zip(nodes, radius, strict=True):
        x0, x1 = max(0, int(x - r - 1)), min(w, int(x + r + 2))
        y0, y1 = max(0, int(y - r - 1)), min(h, int(y + r + 2))
        if x0 >= x1 or y0 >= y1:
            continue
        yy, xx = np.mgrid[y0:y1, x0:x1]
        mask[y0:y1, x0:x1] |= (xx - x) ** 2 + (yy - y) ** 2 <= r * r
    return mask


def _pixel_graph(mask: np.ndarray):
    h, w = mask.shape
    ys, xs = np.nonzero(mask)
    idx = -np.ones(mask.shape, dtype=np.int64)
    idx[ys, xs] = np.arange(len(xs))
    rows, cols, wts = [], [], []
    for dy, dx in ((0, 1), (1, -1), (1, 0), (1, 1)):
        y2, x2 = ys + dy, xs + dx
        ok = (y2 >= 0) & (y2 < h) & (x2 >= 0) & (x2 < w)
        j = np.full(len(xs), -1)
        j[ok] = idx[y2[ok], x2[ok]]
        sel = j >= 0
        rows.append(np.arange(len(xs))[sel])
        cols.append(j[sel])
        wts.append(np.full(sel.sum(), math.hypot(dy, dx)))
    r, c, wt = np.concatenate(rows), np.concatenate(cols), np.concatenate(wts)
    g = coo_matrix((wt, (r, c)), shape=(len(xs), len(xs))).tocsr()
    return g, idx, xs, ys


def _pixel_index(mask: np.ndarray, idx: np.ndarray, p: tuple[float, float]) -> int:
    ys, xs = np.nonzero(mask)
    k = int(np.argmin((xs - p[0]) ** 2 + (ys - p[1]) ** 2))
    return int(idx[ys[k], xs[k]])


def pixel_dijkstra(mask: np.ndarray, source: tuple[float, float]) -> np.ndarray:
    g, idx, xs, ys = _pixel_graph(mask)
    d = dijkstra(g, directed=False, indices=_pixel_index(mask, idx, source))
    out = np.full(mask.shape, np.inf, dtype=np.float32)
    out[ys, xs] = d
    return out


def pixel_shortest_path(mask: np.ndarray, a: tuple[float, float], b: tuple[float, float]) -> np.ndarray:
    g, idx, xs, ys = _pixel_graph(mask)
    ia, ib = _pixel_index(mask, idx, a), _pixel_index(mask, idx, b)
    _, pred = dijkstra(g, directed=False, indices=ia, return_predecessors=True)
    path = [ib]
    while path[-1] != ia:
        p = pred[path[-1]]
        if p < 0:
            raise PhantomError("target not reachable from the outset through vessel pixels")
        path.append(int(p))
    path.reverse()
    return np.stack([xs[path], ys[path]], axis=1)


def _skeleton_neighbours(skel: np.ndarray, y: int, x: int) -> list[tuple[int, int]]:
    """The 8-connected skeleton pixels around (y, x)."""
    h, w = skel.shape
    return [(y + dy, x + dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)
            if (dy or dx) and 0 <= y + dy < h and 0 <= x + dx < w and skel[y + dy, x + dx]]


def _prune_spurs(skel: np.ndarray, min_len: int) -> np.ndarray:
    """Remove skeleton end branches shorter than ``min_len`` px (skeletonization noise)."""
    skel = skel.copy()
    k = np.ones((3, 3), dtype=int)
    for _ in range(2):
        nb = ndimage.convolve(skel.astype(int), k, mode="constant") - 1
        ends = np.argwhere(skel & (nb == 1))
        for y, x in ends:
            branch = [(y, x)]
            cy, cx = y, x
            while len(branch) <= min_len:
                nbrs = [p for p in _skeleton_neighbours(skel, cy, cx) if p not in branch]
                if len(nbrs) != 1:
                    break
                cy, cx = nbrs[0]
                branch.append((cy, cx))
            n_nb = len(_skeleton_neighbours(skel, cy, cx))
            if len(branch) <= min_len and n_nb >= 3:  # a short spur off a junction
                for by, bx in branch[:-1]:
                    skel[by, bx] = False
    return skel


@dataclass
class Tree:
    """The centerline graph as a tree rooted at the outset (shortest-path tree; loops are cut)."""

    parent: np.ndarray  # (N,) int64, -1 at the root and at unreachable nodes
    children: list[list[int]]
    depth: np.ndarray  # (N,) float64 arc length from the outset (px)
    heading: np.ndarray  # (N,) float64 shaft direction angle at each node (rad, image coordinates)
    cum_turn: np.ndarray  # (N,) float64 total absolute turning of the path from the outset (rad)
    on_path: np.ndarray  # (N,) bool: node on the correct path (outset -> target)
    correct_path: np.ndarray  # (K,) node indices from outset to target
    outlet: np.ndarray  # (N,) bool: leaf at the model's edge (an open outlet)
    child_angle: dict[int, np.ndarray]  # branching node -> angle of each child relative to heading
    pixel: np.ndarray  # (N,) int64 flat pixel index (y * W + x) of each node

    @classmethod
    def build(cls, ph: Phantom) -> Tree:
        n = len(ph.nodes)
        e = ph.edges
        lengths = np.linalg.norm(ph.nodes[e[:, 0]] - ph.nodes[e[:, 1]], axis=1).astype(np.float64)
        g = coo_matrix((np.maximum(lengths, 1e-6), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
        ncomp, labels = connected_components(g, directed=False)
        if labels[ph.outset_node] != labels[ph.target_node]:
            raise PhantomError("outset and target are not connected in the centerline graph")
        depth, pred = dijkstra(g, directed=False, indices=ph.outset_node, return_predecessors=True)
        parent = np.where(pred < 0, -1, pred).astype(np.int64)
        parent[ph.outset_node] = -1
        children: list[list[int]] = [[] for _ in range(n)]
        order = np.argsort(depth)
        for v in order:
            if parent[v] >= 0:
                children[parent[v]].append(int(v))
        # shaft heading: direction from the ancestor HEADING_LOOKBACK nodes up to the node
        heading = np.zeros(n)
        cum_turn = np.zeros(n)
        for v in order:
            if not np.isfinite(depth[v]):
                continue
            a = v
            for _ in range(HEADING_LOOKBACK):
                if parent[a] < 0:
                    break
                a = parent[a]
            if a == v:  # the root: point along its first child
                c = children[v][0] if children[v] else v
                d = ph.nodes[c] - ph.nodes[v]
            else:
                d = ph.nodes[v] - ph.nodes[a]
            heading[v] = math.atan2(float(d[1]), float(d[0]))
            if parent[v] >= 0:
                cum_turn[v] = cum_turn[parent[v]] + abs(_wrap(heading[v] - heading[parent[v]]))
        path = [ph.target_node]
        while path[-1] != ph.outset_node:
            path.append(int(parent[path[-1]]))
        path.reverse()
        on_path = np.zeros(n, dtype=bool)
        on_path[path] = True
        h, w = ph.shape
        x, y = ph.nodes[:, 0], ph.nodes[:, 1]
        edge = (x < 2.0) | (x > w - 3.0) | (y < 2.0) | (y > h - 3.0)
        outlet = np.array([not children[v] and edge[v] and v != ph.outset_node for v in range(n)])
        child_angle = {}
        for v in range(n):
            if len(children[v]) >= 2:
                angles = []
                for c in children[v]:
                    end = c
                    for _ in range(2 * HEADING_LOOKBACK):  # look a few px down each child
                        if not children[end]:
                            break
                        end = children[end][0]
                    d = ph.nodes[end] - ph.nodes[v]
                    angles.append(_wrap(math.atan2(float(d[1]), float(d[0])) - heading[v]))
                child_angle[v] = np.asarray(angles)
        xi = np.clip(np.round(x).astype(np.int64), 0, w - 1)
        yi = np.clip(np.round(y).astype(np.int64), 0, h - 1)
        return cls(
            parent,
            children,
            depth,
            heading,
            cum_turn,
            on_path,
            np.asarray(path),
            outlet,
            child_angle,
            yi * w + xi,
        )


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _random_tree(rng: np.random.Generator, pid: str) -> Phantom | None:
    """One attempt at a random tree; ``None`` when vessels collide or the layout is degenerate."""
    size = IMAGE_SIZE
    x0 = float(rng.uniform(40, 100))
    main_r, side_r, small_r = 2.4, 2.0, 1.6
    heading = -math.pi / 2 + rng.uniform(-0.2, 0.2)
    p = (x0, size - 0.5)
    polylines: list[tuple[list[tuple[float, float]], float]] = []
    n_bif = int(rng.integers(3, 6))
    seg_len = rng.uniform(18, 30, size=n_bif + 1)
    seg_len[-1] = rng.uniform(16, 26)
    radius = main_r
    for k in range(n_bif + 1):
        turn = rng.uniform(-0.5, 0.5)
        mid_h = heading + turn / 2
        mid = (p[0] + math.cos(mid_h) * seg_len[k] / 2, p[1] + math.sin(mid_h) * seg_len[k] / 2)
        heading = heading + turn
        q = (mid[0] + math.cos(heading) * seg_len[k] / 2, mid[1] + math.sin(heading) * seg_len[k] / 2)
        if not (8 <= q[0] <= size - 8 and 8 <= q[1] <= size - 8):
            return None
        polylines.append(([p, mid, q], radius))
        if k == n_bif:
            target = q
            break
        triple = k == n_bif - 1
        sides = (-1, 1) if triple else (int(rng.choice([-1, 1])),)
        for s in sides:
            ang = heading + s * rng.uniform(0.6, 1.0)
            to_edge = rng.random() < 0.5
            pts = [q]
            h2, cur = ang, q
            length = rng.uniform(15, 30) if not to_edge else 400
            walked = 0.0
            while walked < length:
                h2 += rng.uniform(-0.15, 0.15)
                nxt = (cur[0] + 6 * math.cos(h2), cur[1] + 6 * math.sin(h2))
                walked += 6
                if not (-0.5 <= nxt[0] <= size - 0.5 and -0.5 <= nxt[1] <= size - 0.5):
                    nxt = (min(max(nxt[0], -0.5), size - 0.5), min(max(nxt[1], -0.5), size - 0.5))
                    pts.append(nxt)
                    break
                pts.append(nxt)
                cur = nxt
            polylines.append((pts, small_r if triple else side_r))
        if triple:  # the correct continuation of a triple bifurcation turns too
            heading += float(rng.choice([-1, 1])) * rng.uniform(0.0, 0.3)
        radius = side_r if k >= 1 else main_r
        if k == n_bif - 1:
            radius = small_r
        p = q
    ph = Phantom.from_polylines(pid, polylines, outset=(x0, size - 0.5), target=target)
    # reject layouts where distinct vessels touch: each vessel pixel must be near one polyline only
    count = np.zeros(ph.shape, dtype=np.int32)
    for pts, r in polylines:
        part = Phantom.from_polylines("tmp", [(pts, r + 1.5)], pts[0], pts[-1])
        count += part.vessel_mask
    junction_px = np.zeros(ph.shape, dtype=bool)
    yy, xx = np.mgrid[: ph.shape[0], : ph.shape[1]]
    for pts, _ in polylines:
        junction_px |= (xx - pts[0][0]) ** 2 + (yy - pts[0][1]) ** 2 <= 12**2
    if (count[~junction_px] > 1).any():
        return None
    try:
        ph.tree  # noqa: B018 - builds and validates the tree
    except PhantomError:
        return None
    if len(ph.bifurcations_on_path()) < 3:
        return None
    return ph
