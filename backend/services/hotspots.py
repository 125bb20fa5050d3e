"""Where a model needs demonstrations: a phantom's regions and states ranked by stored TD error.

The paper reads |δ_TD| as the measure of where the policy generalises worst ("TD error with different
distal tip positions"). This ranks, for one model and one phantom, from the TD errors the worker stored
(``models.TDError``, one per step t of an episode, at the state o_t whose tip is ``Step(t)``'s) — never
recomputed for a view:

- **regions**: pieces of the centreline tree (:func:`regions`): each branch (from the outset, or from a
  bifurcation to the next bifurcation or its end) cut every ``region_px`` of arc length. A step belongs to
  the region of the centreline node nearest its tip (the simulator's tip is on a node; a robot's is put on
  the nearest one, as ``casog.sim.physics.track_rewards`` does). Regions are ranked by mean |δ| over their
  steps, and each names its worst state.
- **states**: the steps of largest |δ| (at most ``per_episode`` from one episode, so that one bad stretch
  does not fill the list), each with its tip, its region, whether the simulator can be put there
  (:func:`replayable`) and how many demonstrations have started there already.

The database does the heavy part: it groups the model's TD errors on the phantom by tip cell (a quarter
pixel: count, sum of |δ|, and the step of largest |δ| per cell, through window functions) and sorts the
top states, so the service reads at most one row per occupied cell plus ``limit`` rows, however many steps
are stored. Cells are then put on their nearest node (a k-d tree); a simulator tip, on a node, lands in
its own node's region.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree
from sqlalchemy import Integer, and_, cast, func, select
from sqlalchemy.orm import Session

from backend import models
from backend.blobs import BlobStore
from backend.errors import NotFound
from backend.services import phantoms
from casog.sim.phantom import Phantom
from casog.sim.physics import SimParams

REGION_PX = 10.0
"""Default arc length of a region along its branch (px); about three actions of travel."""
MIN_REGION_PX, MAX_REGION_PX = 2.0, 100.0


@dataclass
class State:
    """One step o_t of a stored episode and its TD error under the model."""

    episode_id: int
    episode_name: str
    t: int
    td_error: float
    tip_x: float
    tip_y: float
    region_id: int
    seed: int | None
    replayable: bool
    why_not: str | None
    n_demonstrations: int = 0


@dataclass
class Region:
    """A piece of one branch of the centreline tree, with the TD errors of the steps whose tip lies on it."""

    id: int
    branch: int  # branches numbered by the arc length at which they start (0: the one from the outset)
    on_path: bool  # on the correct path (outset → target)
    depth_start: float  # arc length from the outset where the piece starts (px)
    depth_end: float
    points: list[tuple[float, float]]  # (x, y) of its nodes in order, from the node before it
    n_steps: int = 0
    sum_abs: float = 0.0
    max_abs: float | None = None
    worst: State | None = None  # its step of largest |δ|
    n_demonstrations: int = 0  # demonstrations that started in it ("Demonstrate here")

    @property
    def mean_abs(self) -> float | None:
        return self.sum_abs / self.n_steps if self.n_steps else None

    @property
    def label(self) -> str:
        where = "correct path" if self.on_path else "side branch"
        return f"branch {self.branch} ({where}), {self.depth_start:.0f}–{self.depth_end:.0f} px from the outset"


@dataclass
class Hotspots:
    model_id: int
    phantom_id: str
    region_px: float
    n_steps: int  # the model's stored TD errors on this phantom
    regions: list[Region] = field(default_factory=list)  # ranked: largest mean |δ| first, unvisited last
    states: list[State] = field(default_factory=list)  # ranked: largest |δ| first


# ----------------------------------------------------------------------------- regions of a phantom
def regions(phantom: Phantom, region_px: float = REGION_PX) -> tuple[list[Region], np.ndarray]:
    """The phantom's regions and, for each centreline node, the id of its region (−1: not reachable from
    the outset). A branch starts at the outset and at every child of a bifurcation; its nodes are cut into
    pieces of ``region_px`` of arc length, measured from the node it leaves from: piece k holds the nodes
    from k·px (exclusive; the outset itself goes to piece 0) to (k+1)·px (inclusive), so a bifurcation
    ends the piece that reaches it."""
    tree, nodes = phantom.tree, phantom.nodes
    n = len(nodes)
    node_region = np.full(n, -1, dtype=np.int64)
    branch_of = np.full(n, -1, dtype=np.int64)
    base = np.zeros(n)  # arc length where the node's branch starts
    order = [int(v) for v in np.argsort(tree.depth, kind="stable") if np.isfinite(tree.depth[v])]
    n_branches = 0
    pieces: dict[tuple[int, int], int] = {}
    out: list[Region] = []
    for v in order:
        p = int(tree.parent[v])
        if p < 0 or len(tree.children[p]) >= 2:  # the outset, or the first node after a bifurcation
            branch_of[v], base[v] = n_branches, (tree.depth[p] if p >= 0 else 0.0)
            n_branches += 1
        else:
            branch_of[v], base[v] = branch_of[p], base[p]
        k = max(0, math.ceil((tree.depth[v] - base[v]) / region_px - 1e-6) - 1)  # (base + k·px, base + (k+1)·px]
        key = (int(branch_of[v]), k)
        if key not in pieces:
            pieces[key] = len(out)
            start = (nodes[p] if p >= 0 else nodes[v])
            out.append(Region(id=len(out), branch=key[0], on_path=bool(tree.on_path[v]),
                              depth_start=float(base[v] + k * region_px), depth_end=float(tree.depth[v]),
                              points=[(float(start[0]), float(start[1]))]))
        r = out[pieces[key]]
        node_region[v] = r.id
        r.on_path = r.on_path or bool(tree.on_path[v])
        r.depth_end = max(r.depth_end, float(tree.depth[v]))
        r.points.append((float(nodes[v, 0]), float(nodes[v, 1])))
    return out, node_region


class _Locator:
    """Tip (x, y) → the region of its nearest reachable centreline node."""

    def __init__(self, phantom: Phantom, node_region: np.ndarray):
        self.ids = np.flatnonzero(node_region >= 0)
        self.region = node_region[self.ids]
        self.kd = cKDTree(phantom.nodes[self.ids])

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        if len(xy) == 0:
            return np.zeros(0, dtype=np.int64)
        _, k = self.kd.query(np.asarray(xy, dtype=np.float64).reshape(-1, 2))
        return self.region[k]


# ----------------------------------------------------------------------------- queries
CELLS_PER_PX = 4
"""Tips are grouped on a grid of quarter pixels: the simulator's tips sit on centreline nodes about 1 px
apart, so each cell's centre (within 0.18 px of its tips) is nearest to its own tips' node."""


def _cell(col, dialect: str):
    """round(col · CELLS_PER_PX) as an integer, the same on both engines: tips lie inside the image (≥ 0),
    so truncating x + 0.5 floors it on SQLite, whose CAST truncates; PostgreSQL's CAST rounds, so it
    floors first."""
    shifted = col * CELLS_PER_PX + 0.5
    return cast(shifted, Integer) if dialect == "sqlite" else cast(func.floor(shifted), Integer)


def _td_steps(model_id: int, phantom_id: str):
    TD, S, E = models.TDError, models.Step, models.Episode
    return (select().select_from(TD)
            .join(S, and_(S.episode_id == TD.episode_id, S.t == TD.t))
            .join(E, E.id == TD.episode_id)
            .where(TD.model_id == model_id, E.phantom_id == phantom_id))


def _per_cell(db: Session, model_id: int, phantom_id: str) -> list:
    """(cell x, cell y, n, Σ|δ|, episode_id, step, δ, tip_x, tip_y) per tip cell: the step count, the sum
    of |δ| and the step of largest |δ| (ties: the lowest episode id, then t) of every cell where a stored
    step's tip lies."""
    TD, S = models.TDError, models.Step
    dialect = db.get_bind().dialect.name
    px, py = _cell(S.tip_x, dialect).label("px"), _cell(S.tip_y, dialect).label("py")
    part = [_cell(S.tip_x, dialect), _cell(S.tip_y, dialect)]
    absd = func.abs(TD.td_error)
    inner = _td_steps(model_id, phantom_id).add_columns(
        px, py, TD.episode_id, TD.t.label("step"), TD.td_error, S.tip_x, S.tip_y,
        func.count().over(partition_by=part).label("n"),
        func.sum(absd).over(partition_by=part).label("s"),
        func.row_number().over(partition_by=part, order_by=(absd.desc(), TD.episode_id, TD.t)).label("rk"),
    ).subquery()
    q = select(inner.c.px, inner.c.py, inner.c.n, inner.c.s, inner.c.episode_id, inner.c.step, inner.c.td_error,
               inner.c.tip_x, inner.c.tip_y).where(inner.c.rk == 1)
    return list(db.execute(q))


def _top_states(db: Session, model_id: int, phantom_id: str, limit: int, per_episode: int) -> list:
    TD, S = models.TDError, models.Step
    absd = func.abs(TD.td_error)
    inner = _td_steps(model_id, phantom_id).add_columns(
        TD.episode_id, TD.t.label("step"), TD.td_error, S.tip_x, S.tip_y, absd.label("a"),
        func.row_number().over(partition_by=TD.episode_id, order_by=(absd.desc(), TD.t)).label("rk"),
    ).subquery()
    q = (select(inner.c.episode_id, inner.c.step, inner.c.td_error, inner.c.tip_x, inner.c.tip_y)
         .where(inner.c.rk <= per_episode)
         .order_by(inner.c.a.desc(), inner.c.episode_id, inner.c.step).limit(limit))
    return list(db.execute(q))


def _start_cells(db: Session, phantom_id: str) -> list:
    """Where the demonstrations begun at a stored state started: (tip cell x, y, count) of their first steps."""
    E, S = models.Episode, models.Step
    dialect = db.get_bind().dialect.name
    px, py = _cell(S.tip_x, dialect), _cell(S.tip_y, dialect)
    return list(db.execute(
        select(px, py, func.count()).select_from(E).join(S, and_(S.episode_id == E.id, S.t == 0))
        .where(E.phantom_id == phantom_id, E.start_episode_id.is_not(None)).group_by(px, py)))


def _starts_at(db: Session, episode_ids: set[int]) -> dict[tuple[int, int], int]:
    """How many demonstrations began at each (episode, t) of these episodes."""
    if not episode_ids:
        return {}
    E = models.Episode
    q = (select(E.start_episode_id, E.start_t, func.count()).where(E.start_episode_id.in_(episode_ids))
         .group_by(E.start_episode_id, E.start_t))
    return {(int(e), int(t)): int(c) for e, t, c in db.execute(q)}


def simulator_seed(row: models.Episode) -> int | None:
    """The seed the episode was recorded with in the simulator (its meta's ``seed``), or None."""
    seed = row.meta.get("seed") if isinstance(row.meta, dict) else None
    if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed <= 2**31 - 1:
        return None
    return seed


def replayable(row: models.Episode, t: int, params: SimParams | None = None) -> str | None:
    """Why the simulator cannot be put at step ``t`` of ``row`` by replaying its actions from its seed
    (``backend.services.teleop.start_of``), or None when it can be tried: the episode must carry the
    seed it was recorded with, and ``t`` must be a step with an action (0 ≤ t < length) within the
    simulator's step limit. Whether the replay reaches the stored tip is checked when it is replayed."""
    params = params or SimParams()
    if simulator_seed(row) is None:
        return f"episode {row.id} has no simulator seed (it was not recorded in the simulator)"
    if not 0 <= t < row.length:
        return f"step {t} is not a step of episode {row.id} with an action (0 to {row.length - 1})"
    if t >= params.max_steps:
        return f"step {t} lies beyond the simulator's {params.max_steps} steps"
    return None


def rank(db: Session, blobs: BlobStore, model_id: int, phantom_id: str, limit: int = 20, per_episode: int = 1,
         region_px: float = REGION_PX) -> Hotspots:
    """Regions and states of ``phantom_id`` ranked by the stored TD errors of ``model_id``."""
    if db.get(models.Model, model_id) is None:
        raise NotFound(f"model {model_id} does not exist", field="model_id")
    phantom = phantoms.load(db, blobs, phantom_id)
    regs, node_region = regions(phantom, region_px)
    locate = _Locator(phantom, node_region)

    cells = _per_cell(db, model_id, phantom_id)
    best: dict[int, tuple] = {}  # region id -> (sort key, the cell row of its largest |δ|)
    for r, rid in zip(cells, locate(_xy(cells, "px", "py", 1 / CELLS_PER_PX)), strict=True):
        reg = regs[int(rid)]
        reg.n_steps += int(r.n)
        reg.sum_abs += float(r.s)
        key = (-abs(float(r.td_error)), int(r.episode_id), int(r.step))
        if reg.id not in best or key < best[reg.id][0]:
            best[reg.id] = (key, r)
    start_cells = _start_cells(db, phantom_id)
    for (_, _, c), rid in zip(start_cells, locate(_xy(start_cells, 0, 1, 1 / CELLS_PER_PX)), strict=True):
        regs[int(rid)].n_demonstrations += int(c)
    top = _top_states(db, model_id, phantom_id, limit, per_episode)

    # the episode rows of the states shown: at most one per region and ``limit`` more
    ep_ids = {int(r.episode_id) for r in (*(r for _, r in best.values()), *top)}
    rows = {e.id: e for e in db.scalars(select(models.Episode).where(models.Episode.id.in_(ep_ids)))} if ep_ids else {}
    per_state = _starts_at(db, ep_ids)

    def state(r, region_id: int) -> State:
        row = rows[int(r.episode_id)]
        why = replayable(row, int(r.step))
        return State(episode_id=row.id, episode_name=row.name, t=int(r.step), td_error=float(r.td_error),
                     tip_x=float(r.tip_x), tip_y=float(r.tip_y), region_id=region_id,
                     seed=row.meta["seed"] if why is None else None, replayable=why is None, why_not=why,
                     n_demonstrations=per_state.get((row.id, int(r.step)), 0))

    for rid, (key, r) in best.items():
        regs[rid].max_abs, regs[rid].worst = -key[0], state(r, rid)
    states = [state(r, int(rid)) for r, rid in zip(top, locate(_xy(top, "tip_x", "tip_y")), strict=True)]

    ranked = sorted(regs, key=lambda g: (g.mean_abs is None, -(g.mean_abs or 0.0), g.id))
    return Hotspots(model_id=model_id, phantom_id=phantom_id, region_px=region_px,
                    n_steps=sum(g.n_steps for g in regs), regions=ranked, states=states)


def _xy(rows: list, x, y, scale: float = 1.0) -> np.ndarray:
    """(N, 2) float64 of two fields (names, or positions) of result rows, times ``scale``."""
    get = (lambda r, k: r[k]) if isinstance(x, int) else getattr
    return np.array([(float(get(r, x)) * scale, float(get(r, y)) * scale) for r in rows],
                    dtype=np.float64).reshape(-1, 2)


def models_with_td(db: Session, phantom_id: str) -> list[tuple[models.Model, int]]:
    """The models with stored TD errors on the phantom's episodes, newest first, with how many steps."""
    SUM, E, M = models.EpisodeTDSummary, models.Episode, models.Model
    n = func.sum(SUM.n_steps)
    q = (select(M, n).join(SUM, SUM.model_id == M.id).join(E, E.id == SUM.episode_id)
         .where(E.phantom_id == phantom_id).group_by(M.id).order_by(M.id.desc()))
    return [(m, int(c)) for m, c in db.execute(q)]
