"""The algorithms and presets a training job may name (the jobs page builds its choices from it)."""

from __future__ import annotations

from fastapi import APIRouter

from backend.api.deps import READ
from backend.schemas.algorithms import AlgorithmCatalog
from backend.services import algorithms

router = APIRouter(prefix="/algorithms", tags=["jobs"])


@router.get("", dependencies=[READ], response_model=AlgorithmCatalog)
def list_algorithms() -> AlgorithmCatalog:
    """The algorithms (name, family, description) and presets (steps, batch size) that ``POST /jobs`` accepts."""
    return algorithms.catalog()
