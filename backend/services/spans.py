"""Span annotations: a reviewer's label on a time range of an episode ("tip lost 31–38")."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from backend import models
from backend.errors import InvalidInput, NotFound
from backend.schemas.episodes import SpanCreate
from backend.services import episodes
from backend.services.people import Who


def create(db: Session, episode_id: int, body: SpanCreate, author: Who) -> models.EpisodeSpan:
    """Store a span after checking it lies within the episode: ``t_end < length`` (steps with an action)."""
    ep = episodes.get(db, episode_id)
    for name, t in (("t_start", body.t_start), ("t_end", body.t_end)):
        if t >= ep.length:
            raise InvalidInput(f"{name} = {t} is outside episode {ep.id}: its steps are 0..{ep.length - 1}",
                               field=name)
    span = models.EpisodeSpan(episode_id=ep.id, t_start=body.t_start, t_end=body.t_end, label=body.label,
                              note=body.note, author=author.name, author_person_id=author.person_id)
    db.add(span)
    db.commit()
    db.refresh(span)
    return span


def list_for(db: Session, episode_id: int) -> list[models.EpisodeSpan]:
    episodes.get(db, episode_id)
    S = models.EpisodeSpan
    return list(db.scalars(select(S).where(S.episode_id == episode_id).order_by(S.t_start, S.id)))


def delete(db: Session, episode_id: int, span_id: int) -> None:
    episodes.get(db, episode_id)
    span = db.get(models.EpisodeSpan, span_id)
    if span is None or span.episode_id != episode_id:
        raise NotFound(f"episode {episode_id} has no span {span_id}", field="span_id")
    db.delete(span)
    db.commit()
