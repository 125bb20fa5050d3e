"""Reviewing episodes: filter and page, per-step data, frames, raw arrays, flags and notes, spans, and a
model's π and greedy action beside the recorded actions (what the endpoint served, for a delivery)."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Depends, Query, Response

from backend import models
from backend.api.deps import READ, UPLOAD, RuntimeDep, SessionDep, TokenDep
from backend.api.params import (
    IdPath,
    IdQuery,
    Limit,
    Offset,
    OptionalCountQuery,
    OptionalIdQuery,
    StepPath,
    TextQuery,
    content_disposition,
)
from backend.errors import responses
from backend.schemas.common import IsoDate, Page
from backend.schemas.episodes import (
    EpisodeAnnotate,
    EpisodeDetail,
    EpisodeFilter,
    EpisodeListItem,
    EpisodePolicy,
    EpisodePublic,
    EpisodeServed,
    EpisodeSort,
    PolicyModelPublic,
    PolicyStepPublic,
    ServedStepPublic,
    SortKey,
    SpanCreate,
    SpanPublic,
    StepPublic,
    TDModelPublic,
)
from backend.services import episodes, people, spans
from casog.sim.actions import ACTION_NAMES, N_ACTIONS

router = APIRouter(prefix="/episodes", tags=["episodes"])


def episode_filter(operator: TextQuery = None, phantom: TextQuery = None, outcome: TextQuery = None,
                   success: bool | None = None, date_from: IsoDate | None = None, date_to: IsoDate | None = None,
                   flag: TextQuery = None, unflagged: bool | None = None, min_length: OptionalCountQuery = None,
                   max_length: OptionalCountQuery = None, session_id: OptionalIdQuery = None,
                   kind: Annotated[Literal["demonstration", "autonomous", "all"], Query(
                       description="demonstration | autonomous | all")] = "demonstration",
                   label: TextQuery = None, flagged: bool | None = None, robot: TextQuery = None,
                   ) -> EpisodeFilter:
    return EpisodeFilter(operator=operator, phantom=phantom, outcome=outcome, success=success, date_from=date_from,
                         date_to=date_to, flag=flag, unflagged=unflagged, min_length=min_length,
                         max_length=max_length, session_id=session_id, kind=None if kind == "all" else kind,
                         label=label, flagged=flagged, robot=robot)


FilterDep = Annotated[EpisodeFilter, Depends(episode_filter)]


def public(row: models.Episode) -> EpisodePublic:
    return EpisodePublic.model_validate(row, from_attributes=True)


def episode_sort(sort: Annotated[SortKey, Query(description="id | length | episode_reward | backward_steps | "
                                                 "flags (how many) | td_error (mean |TD error|, needs td_model_id) | "
                                                 "disagreement (1 − agreement of td_model_id's greedy actions "
                                                 "with the recorded ones, needs td_model_id)")]
                 = "id",
                 order: Annotated[Literal["asc", "desc"], Query(description="asc | desc")] = "asc",
                 td_model_id: OptionalIdQuery = None) -> EpisodeSort:
    return EpisodeSort(key=sort, order=order, td_model_id=td_model_id)


@router.get("", dependencies=[READ], response_model=Page[EpisodeListItem], responses=responses(404))
def list_episodes(db: SessionDep, f: FilterDep, sort: Annotated[EpisodeSort, Depends(episode_sort)],
                  limit: Limit = 50, offset: Offset = 0) -> Page[EpisodeListItem]:
    """Episodes matching the filter, sorted (by id unless told), one page at a time."""
    rows, total = episodes.list_page(db, f, limit, offset, sort)
    items = [EpisodeListItem.model_validate(r).model_copy(update={"mean_abs_td_error": td, "agreement": ag})
             for r, td, ag in rows]
    return Page[EpisodeListItem](items=items, total=total, limit=limit, offset=offset)


@router.get("/{episode_id}", dependencies=[READ], response_model=EpisodeDetail, responses=responses(404))
def get_episode(db: SessionDep, episode_id: IdPath, td_model_id: OptionalIdQuery = None) -> EpisodeDetail:
    """One episode with its per-step rows (and the TD errors of ``td_model_id`` when given)."""
    row = episodes.get(db, episode_id)
    steps = [StepPublic(t=s.t, action=s.action, action_name=None if s.action is None else ACTION_NAMES[s.action],
                        reward=s.reward, tip_x=s.tip_x, tip_y=s.tip_y, torque=s.torque, on_path=s.on_path,
                        td_error=td) for s, td in episodes.steps(db, episode_id, td_model_id)]
    progress = episodes.td_progress(db, row)
    return EpisodeDetail(**public(row).model_dump(), steps=steps, meta=row.meta, td_computing=progress.computing,
                         td_failed=progress.failed)


@router.get("/{episode_id}/td-models", dependencies=[READ], response_model=list[TDModelPublic],
            responses=responses(404))
def episode_td_models(db: SessionDep, episode_id: IdPath) -> list[TDModelPublic]:
    """The models with per-step TD errors for this episode (the choices for ``?td_model_id=``)."""
    return [TDModelPublic(id=m.id, name=m.name, version=m.version, algorithm=m.algorithm, n_steps=n)
            for m, n in episodes.td_models(db, episode_id)]


NAMES = list(ACTION_NAMES[:N_ACTIONS])


def _policy_model(m: models.Model, p: models.EpisodePolicySummary) -> PolicyModelPublic:
    return PolicyModelPublic(id=m.id, name=m.name, version=m.version, algorithm=m.algorithm, n_steps=p.n_steps,
                             agreement=p.agreement, n_disagree=p.n_disagree)


@router.get("/{episode_id}/policy-models", dependencies=[READ], response_model=list[PolicyModelPublic],
            responses=responses(404))
def episode_policy_models(db: SessionDep, episode_id: IdPath) -> list[PolicyModelPublic]:
    """The models with π stored for this episode and their agreement (the choices for ``/policy``)."""
    return [_policy_model(m, p) for m, p in episodes.policy_models(db, episode_id)]


@router.get("/{episode_id}/policy", dependencies=[READ], response_model=EpisodePolicy, responses=responses(404))
def episode_policy(db: SessionDep, episode_id: IdPath, model_id: IdQuery) -> EpisodePolicy:
    """A model's π over the 10 actions and greedy action at each step beside the recorded action."""
    m, summary, rows = episodes.policy(db, episode_id, model_id)
    steps = [PolicyStepPublic(t=pa.t, action=a, greedy=pa.greedy, greedy_name=ACTION_NAMES[pa.greedy],
                              probs=pa.probs, agrees=pa.agrees) for pa, a in rows]
    return EpisodePolicy(episode_id=episode_id, model=_policy_model(m, summary), steps=steps, action_names=NAMES,
                         disagree_steps=[s.t for s in steps if not s.agrees])


@router.get("/{episode_id}/served", dependencies=[READ], response_model=EpisodeServed, responses=responses(404))
def episode_served(db: SessionDep, episode_id: IdPath) -> EpisodeServed:
    """For an autonomous delivery: what the endpoint served at each step (probabilities, safety events)."""
    sess, rows = episodes.served(db, episode_id)
    steps = [ServedStepPublic(t=r.t, model_id=r.model_id, action=r.action, action_name=ACTION_NAMES[r.action],
                              probs=r.probs, safety=r.safety, torque=r.torque) for r in rows]
    return EpisodeServed(episode_id=episode_id, policy_session=sess, steps=steps, action_names=NAMES,
                         safety_steps=[s.t for s in steps if s.safety])


@router.patch("/{episode_id}", dependencies=[UPLOAD], response_model=EpisodePublic, responses=responses(404))
def annotate_episode(db: SessionDep, token: TokenDep, episode_id: IdPath, body: EpisodeAnnotate) -> EpisodePublic:
    """Set an episode's flags and/or notes."""
    return public(episodes.annotate(db, episode_id, body.flags, body.notes, people.who(token)))


@router.post("/{episode_id}/spans", dependencies=[UPLOAD], response_model=SpanPublic, status_code=201,
             responses=responses(404))
def create_span(db: SessionDep, token: TokenDep, episode_id: IdPath, body: SpanCreate) -> SpanPublic:
    """Label the steps ``t_start..t_end`` of an episode (who made it is recorded as the author: the person,
    else the token's name)."""
    return SpanPublic.model_validate(spans.create(db, episode_id, body, people.who(token)))


@router.get("/{episode_id}/spans", dependencies=[READ], response_model=list[SpanPublic], responses=responses(404))
def list_spans(db: SessionDep, episode_id: IdPath) -> list[SpanPublic]:
    """An episode's spans, by ``t_start``."""
    return [SpanPublic.model_validate(s) for s in spans.list_for(db, episode_id)]


@router.delete("/{episode_id}/spans/{span_id}", dependencies=[UPLOAD], status_code=204, responses=responses(404))
def delete_span(db: SessionDep, episode_id: IdPath, span_id: IdPath) -> Response:
    """Delete one span of an episode."""
    spans.delete(db, episode_id, span_id)
    return Response(status_code=204)


@router.get("/{episode_id}/frames/{t}.png", dependencies=[READ], response_class=Response,
            responses={200: {"content": {"image/png": {}}}, **responses(404)})
def get_frame(db: SessionDep, rt: RuntimeDep, episode_id: IdPath, t: StepPath,
              view: Annotated[Literal["masks", "camera"], Query(description="masks: vessel grey, guidewire white, "
                              "tip red; camera: the top camera's view drawn from them")] = "masks") -> Response:
    """Observation o_t as a PNG: the masks, or the camera view drawn from them."""
    png = episodes.frame_png(db, rt.blobs, episodes.get(db, episode_id), t, view)
    return Response(png, media_type="image/png")


@router.get("/{episode_id}/arrays.npz", dependencies=[READ], response_class=Response,
            responses={200: {"content": {"application/octet-stream": {}}}, **responses(404)})
def get_arrays(db: SessionDep, rt: RuntimeDep, episode_id: IdPath) -> Response:
    """The episode's ``.npz`` exactly as uploaded (library format)."""
    row = episodes.get(db, episode_id)
    return Response(rt.blobs.get(row.blob_key), media_type="application/octet-stream",
                    headers={"Content-Disposition": content_disposition(f"{row.name}.npz")})
