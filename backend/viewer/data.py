"""What the replay viewer shows, assembled from the service layer — and the pure functions it draws with.

No viser here: everything the viewer puts on screen comes from a function of this module, so it is tested
without a browser. The viewer is a backend process with the API's settings (``CASOG_DATABASE_URL``,
``CASOG_DATA_DIR``, ...): it reads the database and the blob store through ``backend.services`` directly,
not over HTTP, so it needs no API token of its own and moves the wire masks without re-encoding them.
Who may see it is decided in front of it, by the service's ``/viewer/`` proxy (``backend.viewer.proxy``).

Coordinates: pixels are ``(x, y)`` with ``y`` down (the camera image); the scene is metres-free world
units, ``PX`` per pixel, ``y`` up, so the phantom looks as on the camera image from above.
"""

from __future__ import annotations

import math
import string
import unicodedata
from dataclasses import dataclass

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from backend import models
from backend.blobs import BlobStore
from backend.services import episodes, jobs, phantoms, registry

PX = 0.01
"""World units per image pixel (a 140 px phantom is 1.4 units wide)."""
STEP_S = 0.5
"""Seconds between two steps on the robot (the bridge calls the policy every 0.5 s): speed 1 = real time."""
GREY = np.array([128, 128, 128], dtype=np.uint8)
"""The colour of a step without a TD error (not computed for this model, or the final observation)."""

# The colour map: viridis sampled at 0, 1/4, 1/2, 3/4, 1 and interpolated linearly between the anchors.
# Fixed (not matplotlib's, which the service does not depend on) so a colour means the same in every view.
COLORMAP_ANCHORS = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]],
                            dtype=np.float64)


@dataclass(frozen=True)
class EpisodeData:
    """One episode as the viewer shows it; per-step arrays have T+1 entries (o_0 .. o_T)."""

    id: int
    name: str
    operator: str
    outcome: str
    kind: str  # demonstration | autonomous
    phantom_id: str
    shape: tuple[int, int]  # (H, W)
    tip: np.ndarray  # (T+1, 2) float pixel (x, y)
    action: np.ndarray  # (T+1,) float, NaN at t = T (no action from the last observation)
    reward: np.ndarray  # (T+1,) float, NaN at t = T
    torque: np.ndarray  # (T+1,) float
    td_error: np.ndarray  # (T+1,) float, NaN where the model has none
    wire: tuple[np.ndarray, ...]  # T+1 arrays (K_t, 2) int pixel (x, y) of the guidewire mask
    greedy: np.ndarray | None = None  # (T+1,) float: the model's greedy action, NaN where none is stored
    agreement: float | None = None  # share of the steps where it is the recorded action (None: not stored)

    @property
    def length(self) -> int:
        """T, the number of actions; steps are 0..T."""
        return len(self.tip) - 1

    @property
    def label(self) -> str:
        return episode_label(self.id, self.operator, self.outcome, self.length)


@dataclass(frozen=True)
class PhantomData:
    id: str
    shape: tuple[int, int]  # (H, W)
    vessel: np.ndarray  # (K, 2) int pixel (x, y) of the vessel mask
    centerline: np.ndarray  # (E, 2, 2) float pixel (x, y) of each centerline edge's ends
    outset: tuple[float, float]
    target: tuple[float, float]


@dataclass(frozen=True)
class Heatmap:
    """Mean TD error by tip position: cells of ``cell`` px over an (H, W) image."""

    cell: int
    mean: np.ndarray  # (ceil(H / cell), ceil(W / cell)) float, NaN where no step fell
    count: np.ndarray  # same shape, int

    def cells(self) -> tuple[np.ndarray, np.ndarray]:
        """Centres (N, 2) pixel (x, y) and means (N,) of the cells that hold at least one step."""
        rows, cols = np.nonzero(self.count)
        centres = np.stack([(cols + 0.5) * self.cell, (rows + 0.5) * self.cell], axis=1).astype(np.float64)
        return centres, self.mean[rows, cols]


# ---- pure functions ------------------------------------------------------------------------------------


def colormap(x: np.ndarray) -> np.ndarray:
    """Values in [0, 1] (clipped) to (N, 3) uint8 colours; NaN → ``GREY``."""
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    out = np.empty((len(x), 3), dtype=np.uint8)
    ok = np.isfinite(x)
    pos = np.clip(x[ok], 0.0, 1.0) * (len(COLORMAP_ANCHORS) - 1)
    lo = np.minimum(np.floor(pos).astype(int), len(COLORMAP_ANCHORS) - 2)
    frac = (pos - lo)[:, None]
    out[ok] = np.rint(COLORMAP_ANCHORS[lo] * (1 - frac) + COLORMAP_ANCHORS[lo + 1] * frac).astype(np.uint8)
    out[~ok] = GREY
    return out


def td_scale(values: np.ndarray, q: float = 95.0) -> float:
    """The TD error that gets the top colour: the ``q``-th percentile of the finite |values| (one outlier
    does not wash the map out); 1.0 when there is none or it is 0."""
    v = np.abs(np.asarray(values, dtype=np.float64))
    v = v[np.isfinite(v)]
    if v.size == 0:
        return 1.0
    top = float(np.percentile(v, q))
    return top if top > 0 else 1.0


def td_colors(values: np.ndarray, vmax: float) -> np.ndarray:
    """TD errors to colours: |δ| / vmax through ``colormap`` (0 dark violet, ≥ vmax yellow); NaN → grey."""
    return colormap(np.abs(np.asarray(values, dtype=np.float64)) / vmax)


def bin_mean(tips: np.ndarray, values: np.ndarray, shape: tuple[int, int], cell: int) -> Heatmap:
    """Mean of ``values`` over the ``cell`` x ``cell`` px squares that the ``tips`` (N, 2) pixel (x, y) fall
    in; tips outside the image and NaN values are left out."""
    h, w = shape
    tips = np.asarray(tips, dtype=np.float64).reshape(-1, 2)
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    rows, cols = math.ceil(h / cell), math.ceil(w / cell)
    keep = (np.isfinite(values) & np.isfinite(tips).all(axis=1) & (tips[:, 0] >= 0) & (tips[:, 0] < w)
            & (tips[:, 1] >= 0) & (tips[:, 1] < h))
    r = (tips[keep, 1] // cell).astype(int)
    c = (tips[keep, 0] // cell).astype(int)
    flat = r * cols + c
    count = np.bincount(flat, minlength=rows * cols).reshape(rows, cols)
    total = np.bincount(flat, weights=values[keep], minlength=rows * cols).reshape(rows, cols)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    return Heatmap(cell=cell, mean=mean, count=count)


def side_by_side_offsets(n: int, width_px: int, gap_px: int = 20) -> list[tuple[float, float]]:
    """Pixel offsets (dx, dy) that put ``n`` phantoms of ``width_px`` next to each other, left to right."""
    return [(float(i * (width_px + gap_px)), 0.0) for i in range(n)]


def to_world(xy: np.ndarray, shape: tuple[int, int], offset: tuple[float, float] = (0.0, 0.0),
             z: float = 0.0) -> np.ndarray:
    """Pixel (x, y) (N, 2), y down, to world points (N, 3), y up, ``PX`` per pixel, shifted by ``offset`` px."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    h = shape[0]
    out = np.empty((len(xy), 3), dtype=np.float32)
    out[:, 0] = (xy[:, 0] + offset[0]) * PX
    out[:, 1] = (h - (xy[:, 1] + offset[1])) * PX
    out[:, 2] = z
    return out


def advance(position: float, speed: float, dt: float, last: int, loop: bool) -> tuple[float, bool]:
    """Playback: the position (in steps, fractional) ``dt`` seconds later at ``speed`` x real time.

    Returns ``(position, playing)``. At the end it stops on the last step (``playing`` false) or, with
    ``loop``, wraps to step 0 — the last step is shown for one step's time like every other one."""
    if last <= 0:
        return 0.0, False
    p = position + speed * dt / STEP_S
    if loop:
        return p % (last + 1), True
    if p >= last:
        return float(last), False
    return p, True


def plot_values(values: np.ndarray, n: int) -> np.ndarray:
    """A series for the charts: ``n`` finite values. A missing value holds the one before it (the first
    finite one at the start), a shorter episode holds its last step; all missing → zeros. (viser's uPlot
    stops drawing a chart whose updated data holds a NaN.)"""
    v = np.asarray(values, dtype=np.float64)[:n]
    out = np.full(n, np.nan)
    out[: len(v)] = v
    ok = np.isfinite(out)
    if not ok.any():
        return np.zeros(n)
    idx = np.where(ok, np.arange(n), 0)
    np.maximum.accumulate(idx, out=idx)
    filled = out[idx]
    filled[: np.argmax(ok)] = out[np.argmax(ok)]
    return filled


def step_of(position: float, last: int) -> int:
    """The step shown at a playback position."""
    return int(min(max(math.floor(position), 0), last))


def episode_label(episode_id: int, operator: str, outcome: str, length: int) -> str:
    """A dropdown option (viser shows those as plain text, never as markdown)."""
    return f"#{episode_id} {operator} · {outcome} · {length} steps"


_MARKDOWN_ESCAPES = {ord(c): "\\" + c for c in string.punctuation}


def plain(value: object, limit: int = 200) -> str:
    """``value`` as literal text inside viser's markdown: what a user named (a dataset, a model, an
    operator, a note) can never become markup.

    viser renders markdown with raw HTML on (``<iframe srcdoc=…>``, ``<img onerror=…>`` would run in the
    viewer's page) and GFM on top, and its server reads local images for ``![…](…)``. CommonMark lets
    any ASCII punctuation be backslash-escaped into itself, so every one is: no ``<``, ``&``, ``[``, ``*``,
    ``|``, backtick or ``!`` keeps a meaning. Line breaks and other control or format characters become
    spaces (a new line could start a block: a heading, a table row, an indented code block), and the
    text is cut at ``limit`` characters."""
    text = "".join(" " if unicodedata.category(ch)[0] in ("C", "Z") and ch != " " else ch for ch in str(value))
    text = " ".join(text.split())
    if len(text) > limit:
        text = text[: limit - 1] + "…"
    return text.translate(_MARKDOWN_ESCAPES)


# ---- reading the database ------------------------------------------------------------------------------


def episode_choices(db: Session, limit: int = 1000) -> list[tuple[int, str]]:
    """(id, label) of the newest ``limit`` episodes, demonstrations and autonomous deliveries, by id."""
    E = models.Episode
    rows = db.execute(select(E.id, models.Operator.anon_id, E.outcome, E.length)
                      .join(models.Operator, models.Operator.id == E.operator_id)
                      .order_by(E.id.desc()).limit(limit)).all()
    return [(r.id, episode_label(r.id, r.anon_id, r.outcome, r.length)) for r in reversed(rows)]


def model_choices(db: Session) -> list[tuple[int, str]]:
    """(id, ``name:vN``) of every model version."""
    return [(m.id, registry.label(m)) for m in registry.list_all(db)]


def default_model(db: Session) -> int | None:
    """The deployed model, else the newest one, else none."""
    dep = registry.current_deployment(db)
    if dep is not None:
        return dep.model_id
    return db.scalar(select(models.Model.id).order_by(models.Model.id.desc()).limit(1))


def no_td_errors_note(db: Session, episode_id: int) -> str:
    """What to do about an episode without TD errors (the episode page says the same): train a model on a
    dataset holding it — or wait for the queued or running job that does (``casog serve --seed-demo`` queues
    one on the demonstrations), named with its state."""
    scored = [plain(registry.label(m)) for m, _ in episodes.td_models(db, episode_id)]
    if scored:
        return f"Episode {episode_id} has TD errors under {', '.join(scored)}: choose one under TD model."
    row = db.get(models.Episode, episode_id)
    progress = episodes.td_progress(db, row) if row is not None else episodes.TDProgress([], {})
    if progress.computing:  # an autonomous delivery, scored by the models that served it after it closed
        return (f"**TD errors being computed** for episode {episode_id} under the model(s) that served it "
                f"({', '.join(f'model {m}' for m in progress.computing)}): press Refresh lists when they are stored.")
    if progress.failed:
        return (f"**TD errors failed** for episode {episode_id}: "
                + "; ".join(f"model {m}: {plain(why)}" for m, why in progress.failed.items())
                + ". Train a model on a dataset holding it (the service's Jobs page) for TD errors of another one.")
    active = jobs.active_for_episode(db, episode_id)
    if not active:
        return (f"**No TD errors yet** for episode {episode_id}: train a model on a dataset holding it (the "
                "service's Jobs page), then press Refresh lists and choose it under TD model.")
    j = active[0]
    ds = db.get(models.Dataset, j.dataset_id)
    more = f" (and {len(active) - 1} more)" if len(active) > 1 else ""
    return (f"**No TD errors yet** for episode {episode_id}: training job {j.id} ({plain(j.algorithm)}, preset "
            f"{plain(j.preset)}, dataset “{plain(ds.name if ds else j.dataset_id)}”) is {plain(jobs.describe_state(j))}"
            f"{more}. When it has finished, press Refresh lists and choose its model under TD model.")


def model_greedy(db: Session, episode_id: int, model_id: int | None, n: int) -> tuple[np.ndarray | None, float | None]:
    """The model's stored greedy action at each of the ``n`` observations (NaN where none: the last one) and
    its agreement with the recorded actions — what the worker stored with the TD errors; (None, None) without."""
    summary = None if model_id is None else db.get(models.EpisodePolicySummary, (model_id, episode_id))
    if summary is None:
        return None, None
    PA = models.PolicyAction
    out = np.full(n, np.nan)
    for t, g in db.execute(select(PA.t, PA.greedy).where(PA.model_id == model_id, PA.episode_id == episode_id)):
        if 0 <= t < n:
            out[t] = g
    return out, float(summary.agreement)


def load_episode(db: Session, blobs: BlobStore, episode_id: int, model_id: int | None) -> EpisodeData:
    """An episode's per-step rows (with ``model_id``'s TD errors and greedy actions) and its wire masks
    (from its arrays)."""
    row = episodes.get(db, episode_id)
    steps = episodes.steps(db, episode_id, model_id)
    arrays = episodes.load_arrays(blobs, row)
    greedy, agreement = model_greedy(db, episode_id, model_id, len(steps))

    def col(get) -> np.ndarray:
        return np.array([np.nan if (v := get(s, td)) is None else float(v) for s, td in steps], dtype=np.float64)

    wire = tuple(np.argwhere(m)[:, ::-1].astype(np.int32) for m in arrays.wire)  # (y, x) -> (x, y)
    return EpisodeData(
        id=row.id, name=row.name, operator=row.operator.anon_id, outcome=row.outcome, kind=row.session.kind,
        phantom_id=row.phantom_id, shape=(row.height, row.width),
        tip=np.array([[s.tip_x, s.tip_y] for s, _ in steps], dtype=np.float64).reshape(-1, 2),
        action=col(lambda s, td: s.action), reward=col(lambda s, td: s.reward),
        torque=col(lambda s, td: s.torque), td_error=col(lambda s, td: td), wire=wire, greedy=greedy,
        agreement=agreement)


def load_phantom(db: Session, blobs: BlobStore, phantom_id: str) -> PhantomData:
    """The phantom's vessel mask pixels and centerline segments."""
    ph = phantoms.load(db, blobs, phantom_id)
    nodes = np.asarray(ph.nodes, dtype=np.float64)
    edges = np.asarray(ph.edges, dtype=np.int64).reshape(-1, 2)
    return PhantomData(id=ph.id, shape=tuple(ph.shape), vessel=np.argwhere(ph.vessel_mask)[:, ::-1].astype(np.int32),
                       centerline=nodes[edges], outset=tuple(map(float, ph.outset)),
                       target=tuple(map(float, ph.target)))


def td_heatmap(db: Session, model_id: int, phantom_id: str, shape: tuple[int, int], cell: int = 5) -> Heatmap:
    """Dataset-wide mean TD error of ``model_id`` by tip position: every step it has a TD error for, on
    episodes of this phantom (the model's TD job covers its training dataset)."""
    S, TD, E = models.Step, models.TDError, models.Episode
    rows = db.execute(select(S.tip_x, S.tip_y, TD.td_error)
                      .join(TD, (TD.episode_id == S.episode_id) & (TD.t == S.t))
                      .join(E, E.id == S.episode_id)
                      .where(TD.model_id == model_id, E.phantom_id == phantom_id)).all()
    arr = np.array(rows, dtype=np.float64).reshape(-1, 3)
    return bin_mean(arr[:, :2], arr[:, 2], shape, cell)

