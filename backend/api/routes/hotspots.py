"""Where a model needs demonstrations: the phantom's regions and states ranked by stored TD error."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from backend.api.deps import READ, RuntimeDep, SessionDep
from backend.api.params import IdQuery
from backend.errors import responses
from backend.schemas.common import KEY_PATTERN
from backend.schemas.hotspots import (
    HOTSPOT_MAX_STATES,
    HotspotModel,
    HotspotRegion,
    HotspotsPublic,
    HotspotState,
)
from backend.services import hotspots

router = APIRouter(prefix="/hotspots", tags=["hotspots"])

PhantomQuery = Annotated[str, Query(min_length=1, max_length=100, pattern=KEY_PATTERN, description="a phantom id")]


def _state(s: hotspots.State) -> HotspotState:
    return HotspotState.model_validate(s, from_attributes=True)


def _region(g: hotspots.Region) -> HotspotRegion:
    return HotspotRegion(id=g.id, branch=g.branch, on_path=g.on_path, depth_start=g.depth_start,
                         depth_end=g.depth_end, label=g.label, points=g.points, n_steps=g.n_steps,
                         mean_abs_td_error=g.mean_abs, max_abs_td_error=g.max_abs,
                         worst=None if g.worst is None else _state(g.worst), n_demonstrations=g.n_demonstrations)


@router.get("", dependencies=[READ], response_model=HotspotsPublic, responses=responses(404))
def get_hotspots(
    db: SessionDep, rt: RuntimeDep, model_id: IdQuery, phantom_id: PhantomQuery = "default",
    limit: Annotated[int, Query(ge=1, le=HOTSPOT_MAX_STATES, description="how many top states")] = 20,
    per_episode: Annotated[int, Query(ge=1, le=HOTSPOT_MAX_STATES,
                                      description="at most this many top states from one episode")] = 1,
    region_px: Annotated[float, Query(ge=hotspots.MIN_REGION_PX, le=hotspots.MAX_REGION_PX,
                                      description="arc length of a region along its branch (px)")]
    = hotspots.REGION_PX,
) -> HotspotsPublic:
    """The phantom's regions ranked by mean |TD error| of ``model_id`` and its top states by |TD error|."""
    h = hotspots.rank(db, rt.blobs, model_id, phantom_id, limit=limit, per_episode=per_episode, region_px=region_px)
    return HotspotsPublic(model_id=h.model_id, phantom_id=h.phantom_id, region_px=h.region_px, n_steps=h.n_steps,
                          regions=[_region(g) for g in h.regions], states=[_state(s) for s in h.states])


@router.get("/models", dependencies=[READ], response_model=list[HotspotModel])
def models_with_td(db: SessionDep, phantom_id: PhantomQuery = "default") -> list[HotspotModel]:
    """The models with TD errors stored on the phantom's episodes (newest first), with how many steps."""
    return [HotspotModel(id=m.id, name=m.name, version=m.version, algorithm=m.algorithm, n_steps=n)
            for m, n in hotspots.models_with_td(db, phantom_id)]
