"""Reviewing episodes: filters and paging, per-step data, frames, flags and notes, operator statistics."""

from __future__ import annotations

import io
from typing import NamedTuple

import cv2
import numpy as np
from sqlalchemy import Float, Select, case, cast, exists, func, null, select
from sqlalchemy.orm import Session, selectinload

from backend import models
from backend.blobs import BlobStore
from backend.errors import InvalidInput, NotFound
from backend.schemas.episodes import EpisodeFilter, EpisodeSort
from backend.schemas.operators import OperatorPhantomStats, OperatorStats, OperatorStatsTable
from backend.services import phantoms
from backend.services.people import Who
from casog.data.episode import Episode, episode_from_npz

ANNOTATIONS = [selectinload(models.Episode.flags), selectinload(models.Episode.spans)]
"""What every episode answer carries besides its columns: flags and spans, loaded in one query each."""


def filtered(f: EpisodeFilter) -> Select:
    """``SELECT episodes`` restricted by the filter (every condition in SQL)."""
    E = models.Episode
    q = select(E)
    if f.operator is not None:
        q = q.join(models.Operator, models.Operator.id == E.operator_id).where(models.Operator.anon_id == f.operator)
    if f.kind is not None or f.robot is not None:
        q = q.join(models.DemoSession, models.DemoSession.id == E.session_id)
    if f.kind is not None:
        q = q.where(models.DemoSession.kind == f.kind)
    if f.robot is not None:
        q = q.where(models.DemoSession.robot == f.robot)
    if f.phantom is not None:
        q = q.where(E.phantom_id == f.phantom)
    if f.outcome is not None:
        q = q.where(E.outcome == f.outcome)
    if f.success is not None:
        q = q.where(E.success.is_(f.success))
    if f.date_from is not None:
        q = q.where(E.date >= f.date_from)
    if f.date_to is not None:
        q = q.where(E.date <= f.date_to)
    if f.min_length is not None:
        q = q.where(E.length >= f.min_length)
    if f.max_length is not None:
        q = q.where(E.length <= f.max_length)
    if f.session_id is not None:
        q = q.where(E.session_id == f.session_id)
    if f.flag is not None:
        q = q.where(exists().where(models.EpisodeFlag.episode_id == E.id, models.EpisodeFlag.flag == f.flag))
    if f.unflagged:
        q = q.where(~exists().where(models.EpisodeFlag.episode_id == E.id))
    if f.flagged:
        q = q.where(exists().where(models.EpisodeFlag.episode_id == E.id))
    if f.label is not None:
        q = q.where(exists().where(models.EpisodeSpan.episode_id == E.id, models.EpisodeSpan.label == f.label))
    return q


def list_page(db: Session, f: EpisodeFilter, limit: int, offset: int, sort: EpisodeSort | None = None,
              ) -> tuple[list[tuple[models.Episode, float | None, float | None]], int]:
    """One page of the filtered episodes in the sort's order, each with its mean |TD error| and its
    agreement under the sort's ``td_model_id`` (None without one), and how many match in all."""
    sort = sort or EpisodeSort()
    E, SUM, PSUM = models.Episode, models.EpisodeTDSummary, models.EpisodePolicySummary
    if sort.key in ("td_error", "disagreement") and sort.td_model_id is None:
        raise InvalidInput(f"sorting by {sort.key} needs the model: give td_model_id", field="td_model_id")
    if sort.td_model_id is not None and db.get(models.Model, sort.td_model_id) is None:
        raise NotFound(f"model {sort.td_model_id} not found", field="td_model_id")
    q = filtered(f)
    total = db.scalar(select(func.count()).select_from(q.subquery())) or 0
    if sort.td_model_id is not None:
        q = (q.outerjoin(SUM, (SUM.episode_id == E.id) & (SUM.model_id == sort.td_model_id))
             .outerjoin(PSUM, (PSUM.episode_id == E.id) & (PSUM.model_id == sort.td_model_id))
             .add_columns(SUM.mean_abs_td_error, PSUM.agreement))
    else:
        q = q.add_columns(cast(null(), Float).label("mean_abs_td_error"), cast(null(), Float).label("agreement"))
    n_flags = select(func.count()).where(models.EpisodeFlag.episode_id == E.id).correlate(E).scalar_subquery()
    key = {"id": E.id, "length": E.length, "episode_reward": E.episode_reward, "backward_steps": E.backward_steps,
           "flags": n_flags, "td_error": SUM.mean_abs_td_error, "disagreement": PSUM.agreement}[sort.key]
    # disagreement = 1 − agreement: its order is agreement's reversed (and reads the (model, agreement) index)
    desc = (sort.order == "desc") != (sort.key == "disagreement")
    first = key.desc() if desc else key.asc()
    q = q.order_by(first.nulls_last() if sort.key in ("td_error", "disagreement") else first)
    if sort.key != "id":
        q = q.order_by(E.id)  # ties in a fixed order, so pages neither repeat nor skip an episode
    rows = db.execute(q.options(*ANNOTATIONS).limit(limit).offset(offset)).all()
    return [(ep, None if td is None else float(td), None if ag is None else float(ag)) for ep, td, ag in rows], total


def ids(db: Session, f: EpisodeFilter) -> list[int]:
    return list(db.scalars(filtered(f).with_only_columns(models.Episode.id).order_by(models.Episode.id)))


def get(db: Session, episode_id: int) -> models.Episode:
    row = db.get(models.Episode, episode_id, options=ANNOTATIONS)
    if row is None:
        raise NotFound(f"episode {episode_id} not found")
    return row


def steps(db: Session, episode_id: int, td_model_id: int | None = None) -> list[tuple[models.Step, float | None]]:
    """The per-step rows, with the TD error of ``td_model_id`` at each step where it was computed."""
    S = models.Step
    if td_model_id is None:
        return [(s, None) for s in db.scalars(select(S).where(S.episode_id == episode_id).order_by(S.t))]
    TD = models.TDError
    q = (select(S, TD.td_error).outerjoin(TD, (TD.episode_id == S.episode_id) & (TD.t == S.t)
                                         & (TD.model_id == td_model_id))
         .where(S.episode_id == episode_id).order_by(S.t))
    return [(s, td) for s, td in db.execute(q)]


def td_models(db: Session, episode_id: int) -> list[tuple[models.Model, int]]:
    """The model versions with TD errors stored for this episode, and how many steps each covers."""
    get(db, episode_id)
    TD, M = models.TDError, models.Model
    n = (select(TD.model_id, func.count().label("n")).where(TD.episode_id == episode_id)
         .group_by(TD.model_id).subquery())
    return [(m, k) for m, k in db.execute(select(M, n.c.n).join(n, n.c.model_id == M.id).order_by(M.id))]


def policy_models(db: Session, episode_id: int) -> list[tuple[models.Model, models.EpisodePolicySummary]]:
    """The model versions with π stored for this episode, each with its agreement summary, by model id."""
    get(db, episode_id)
    M, PSUM = models.Model, models.EpisodePolicySummary
    return [(m, p) for m, p in db.execute(select(M, PSUM).join(PSUM, PSUM.model_id == M.id)
                                          .where(PSUM.episode_id == episode_id).order_by(M.id))]


TD_FAILED_KEY = "td_failed"
"""``Episode.meta`` key of an autonomous delivery: {model id: why its TD errors could not be computed}."""


class TDProgress(NamedTuple):
    """Where the TD errors of a delivery stand for the models that served it (``meta["model_ids"]``):
    the ones still being computed (the queue task runs after the delivery closed) and the failed ones."""

    computing: list[int]
    failed: dict[int, str]


def td_progress(db: Session, row: models.Episode) -> TDProgress:
    """What the queue task after a policy session closed has done for ``row``: a serving model is done
    once its TD errors or its π (a model without Q) are stored, failed once the task said so."""
    meta = row.meta or {}
    served = [int(m) for m in meta.get("model_ids", [])]
    failed = {int(m): str(why) for m, why in (meta.get(TD_FAILED_KEY) or {}).items()}
    if not served:
        return TDProgress([], {})
    done = set(db.scalars(select(models.TDError.model_id).where(models.TDError.episode_id == row.id).distinct()))
    done |= set(db.scalars(select(models.EpisodePolicySummary.model_id)
                           .where(models.EpisodePolicySummary.episode_id == row.id)))
    return TDProgress([m for m in served if m not in done and m not in failed],
                      {m: why for m, why in failed.items() if m not in done})


def record_td_outcome(db: Session, episode_id: int, model_id: int, failure: str | None) -> None:
    """Keep (``failure``: why) or clear (None: stored after all) a model's TD-error failure on an episode."""
    row = db.get(models.Episode, episode_id)
    if row is None:
        return
    failed = {k: v for k, v in ((row.meta or {}).get(TD_FAILED_KEY) or {}).items() if k != str(model_id)}
    if failure is not None:
        failed[str(model_id)] = failure[:300]
    meta = {k: v for k, v in (row.meta or {}).items() if k != TD_FAILED_KEY}
    row.meta = {**meta, TD_FAILED_KEY: failed} if failed else meta  # a new dict: the JSON column sees the change


class StoredPolicy(NamedTuple):
    """A model's stored π on an episode: the model, its agreement summary, and per step the stored row
    with the recorded action (None at o_T)."""

    model: models.Model
    summary: models.EpisodePolicySummary
    steps: list[tuple[models.PolicyAction, int | None]]


class Served(NamedTuple):
    """What the policy endpoint served in an autonomous delivery: its session id and steps, by t."""

    session_id: str | None
    steps: list[models.PolicyStep]


def policy(db: Session, episode_id: int, model_id: int) -> StoredPolicy:
    """A model's stored π and greedy action at each step of the episode, with the recorded action."""
    get(db, episode_id)
    m = db.get(models.Model, model_id)
    if m is None:
        raise NotFound(f"model {model_id} not found", field="model_id")
    summary = db.get(models.EpisodePolicySummary, (model_id, episode_id))
    if summary is None:
        raise NotFound(f"model {model_id} has no π stored for episode {episode_id} (the worker computes it with "
                       "the TD errors, after training on a dataset holding the episode)", field="model_id")
    PA, S = models.PolicyAction, models.Step
    q = (select(PA, S.action).outerjoin(S, (S.episode_id == PA.episode_id) & (S.t == PA.t))
         .where(PA.episode_id == episode_id, PA.model_id == model_id).order_by(PA.t))
    return StoredPolicy(m, summary, [(pa, a) for pa, a in db.execute(q)])


def served(db: Session, episode_id: int) -> Served:
    """An autonomous delivery's served steps (``policy_steps``: action, probabilities, safety flag), by t;
    (None, []) for an episode no policy session made."""
    ep = get(db, episode_id)
    sid = (ep.meta or {}).get("policy_session")  # written when the delivery closed into this episode
    sess = db.get(models.PolicySession, sid) if isinstance(sid, str) else None
    if sess is None or sess.episode_id != episode_id:
        return Served(None, [])
    P = models.PolicyStep
    return Served(sess.id, list(db.scalars(select(P).where(P.session_id == sess.id, P.t <= ep.length).order_by(P.t))))


def annotate(db: Session, episode_id: int, flags: list[str] | None, notes: str | None,
             by: Who | None = None) -> models.Episode:
    """Replace the flags and/or the notes; ``by`` (who writes the notes) is kept with them."""
    row = get(db, episode_id)
    if flags is not None:
        clean = sorted({f.strip() for f in flags if f.strip()})
        if any(len(f) > 50 for f in clean):
            raise InvalidInput("a flag is at most 50 characters", field="flags")
        row.flags = [models.EpisodeFlag(episode_id=row.id, flag=f) for f in clean]
    if notes is not None:
        row.notes = notes
        row.notes_by, row.notes_by_person_id = (None, None) if by is None else (by.name, by.person_id)
    db.commit()
    db.refresh(row)
    return row


def load_arrays(blobs: BlobStore, row: models.Episode) -> Episode:
    with np.load(io.BytesIO(blobs.get(row.blob_key)), allow_pickle=False) as z:
        return episode_from_npz(z, row.name)


FRAME_VIEWS = ("masks", "camera")
CAMERA_SCALE = 3  # the camera view is drawn at 3x the observation's pixels, as a top camera sees more


def frame_png(db: Session, blobs: BlobStore, row: models.Episode, t: int, view: str = "masks") -> bytes:
    """Observation o_t as a PNG. ``masks``: vessel mask grey, guidewire white, tip red. ``camera``: the
    top camera's view drawn from the same masks by the library's camera model
    (``casog.sim.render.camera_frame``) — episodes store masks, not the camera's frames."""
    ep = load_arrays(blobs, row)
    if not 0 <= t <= ep.length:
        raise NotFound(f"episode {row.id} has observations 0..{ep.length}, not {t}", field="t")
    vessel = phantoms.vessel_mask(blobs, phantoms.get_row(db, row.phantom_id))
    if view == "camera":
        from casog.sim.render import camera_frame

        rgb = camera_frame(vessel, ep.wire[t], rng=np.random.default_rng(t), scale=CAMERA_SCALE)
        img = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    elif view == "masks":
        img = np.zeros((*ep.image_shape, 3), dtype=np.uint8)
        img[vessel] = (90, 90, 90)
        img[ep.wire[t]] = (255, 255, 255)
        x, y = ep.tip[t]
        if 0 <= x < img.shape[1] and 0 <= y < img.shape[0]:
            img[int(y), int(x)] = (0, 0, 255)  # BGR
    else:
        raise InvalidInput(f"unknown view {view!r}; known: {list(FRAME_VIEWS)}", field="view")
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def operator_stats(db: Session, f: EpisodeFilter) -> OperatorStatsTable:
    """The paper's volunteer table, computed by the database: backward steps averaged over successes."""
    base = filtered(f).subquery()
    O = models.Operator
    cols = (
        func.count().label("episodes"),
        func.sum(case((base.c.success, 1), else_=0)).label("successes"),
        func.avg(case((base.c.success, base.c.backward_steps), else_=None)).label("mean_backward_steps"),
        func.avg(base.c.episode_reward).label("mean_episode_reward"),
        func.avg(base.c.high_speed_rotations).label("mean_high_speed_rotations"),
        func.avg(base.c.low_speed_rotations).label("mean_low_speed_rotations"),
        func.avg(base.c.length).label("mean_steps"),
    )
    per = db.execute(select(O.anon_id, *cols).join(base, base.c.operator_id == O.id)
                     .group_by(O.anon_id).order_by(O.anon_id)).all()
    overall = db.execute(select(*cols).select_from(base)).one()
    # each operator on each phantom: where one operator's demonstrations fail, not only whose
    pairs = db.execute(select(O.anon_id, base.c.phantom_id, *cols).join(base, base.c.operator_id == O.id)
                       .group_by(O.anon_id, base.c.phantom_id).order_by(O.anon_id, base.c.phantom_id)).all()

    def row(name: str, r) -> dict:
        n, s = int(r.episodes), int(r.successes or 0)
        return dict(
            operator=name, episodes=n, successes=s, success_rate=s / n if n else 0.0,
            mean_backward_steps=None if r.mean_backward_steps is None else float(r.mean_backward_steps),
            mean_episode_reward=float(r.mean_episode_reward or 0.0),
            mean_high_speed_rotations=float(r.mean_high_speed_rotations or 0.0),
            mean_low_speed_rotations=float(r.mean_low_speed_rotations or 0.0),
            mean_steps=None if r.mean_steps is None else float(r.mean_steps))

    return OperatorStatsTable(operators=[OperatorStats(**row(r.anon_id, r)) for r in per],
                              overall=OperatorStats(**row("all", overall)) if overall.episodes else None,
                              by_phantom=[OperatorPhantomStats(phantom=r.phantom_id, **row(r.anon_id, r)) for r in pairs])
