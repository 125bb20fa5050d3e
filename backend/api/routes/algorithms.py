"""The algorithms and presets a training job may name (the jobs page builds its choices from it)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import Response

from backend.api.deps import READ
from backend.schemas.algorithms import AlgorithmCatalog
from backend.services import algorithms

router = APIRouter(prefix="/algorithms", tags=["jobs"])


@router.get("", dependencies=[READ], response_model=AlgorithmCatalog)
async def list_algorithms() -> Response:
    """The algorithms (name, family, description) and presets (steps, batch size) that ``POST /jobs`` accepts.

    A constant: built once per process (at start-up) and answered on the event loop as the same bytes —
    no trip to the threadpool, which a busy service may have filled."""
    return Response(algorithms.catalog_json(), media_type="application/json")
