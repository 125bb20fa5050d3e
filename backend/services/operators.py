"""Operators (anonymised) and their statistics."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from backend import models
from backend.schemas.episodes import EpisodeFilter
from backend.schemas.operators import OperatorStatsTable
from backend.services import episodes


def list_all(db: Session) -> list[models.Operator]:
    return list(db.scalars(select(models.Operator).order_by(models.Operator.anon_id)))


def stats(db: Session, f: EpisodeFilter) -> OperatorStatsTable:
    return episodes.operator_stats(db, f)
