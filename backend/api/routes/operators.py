"""Operators and their statistics (the paper's volunteer table)."""

from __future__ import annotations

from fastapi import APIRouter

from backend.api.deps import READ, SessionDep
from backend.api.routes.episodes import FilterDep
from backend.schemas.operators import OperatorPublic, OperatorStatsTable
from backend.services import operators

router = APIRouter(prefix="/operators", tags=["operators"])


@router.get("", dependencies=[READ], response_model=list[OperatorPublic])
def list_operators(db: SessionDep) -> list:
    """All operators."""
    return operators.list_all(db)


@router.get("/stats", dependencies=[READ], response_model=OperatorStatsTable)
def operator_stats(db: SessionDep, f: FilterDep) -> OperatorStatsTable:
    """Per-operator success, mean backward steps (over successes), reward and rotations, from SQL."""
    return operators.stats(db, f)
