"""The vessel tree's geometry: its pixels and its centerline.

- the vessel mask rasterised from centerline nodes and radii (:func:`rasterize`);
- the 8-connected graph of vessel pixels and Dijkstra over it (:func:`pixel_dijkstra`, the reward's
  distances; :func:`pixel_shortest_path`);
- skeleton cleaning for phantoms made from a mask image (:func:`prune_spurs`);
- the centerline graph as a tree rooted at the outset (:class:`Tree`): parents, depths, shaft headings,
  the correct path, outlets and the branch angles the tip chooses between.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from casog.sim.errors import PhantomError

if TYPE_CHECKING:
    from casog.sim.phantom import Phantom

HEADING_LOOKBACK = 4  # nodes behind the tip that define the shaft's local direction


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


def pixel_graph(mask: np.ndarray):
    """(graph, idx, xs, ys): the set pixels of ``mask`` as nodes ``k`` at ``(xs[k], ys[k])``, their
    8-neighbours as edges weighted by the step length (1 or √2); ``idx`` maps (y, x) to ``k``, −1 elsewhere."""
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
    """(H, W) float32: distance over the mask's pixels from the pixel nearest ``source``; inf off the mask."""
    g, idx, xs, ys = pixel_graph(mask)
    d = dijkstra(g, directed=False, indices=_pixel_index(mask, idx, source))
    out = np.full(mask.shape, np.inf, dtype=np.float32)
    out[ys, xs] = d
    return out


def pixel_shortest_path(mask: np.ndarray, a: tuple[float, float], b: tuple[float, float]) -> np.ndarray:
    """(K, 2) int (x, y): the shortest path over the mask's pixels from the pixel nearest ``a`` to that nearest ``b``."""
    g, idx, xs, ys = pixel_graph(mask)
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


def prune_spurs(skel: np.ndarray, min_len: int) -> np.ndarray:
    """Remove skeleton end branches shorter than ``min_len`` px (skeletonization noise)."""
    from scipy import ndimage  # here, not at import: only masks are skeletonised (0.35 s a process)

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

    @cached_property
    def py(self) -> TreeLists:
        """The per-node arrays the per-step physics reads one element at a time, as Python lists: the same
        float64 / int / bool values, read ~10× faster than a NumPy scalar index."""
        return TreeLists(self.parent.tolist(), self.depth.tolist(), self.cum_turn.tolist(),
                         self.on_path.tolist(), self.outlet.tolist())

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


@dataclass(frozen=True)
class TreeLists:
    """:attr:`Tree.py`: plain-list copies of some of :class:`Tree`'s per-node arrays."""

    parent: list[int]
    depth: list[float]
    cum_turn: list[float]
    on_path: list[bool]
    outlet: list[bool]


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi
