"""The replay viewer's entrance: a short-lived link that the ``/viewer/`` proxy accepts (docs/viewer.md)."""

from __future__ import annotations

from fastapi import APIRouter

from backend.api.deps import READ, SessionDep, SettingsDep, TokenDep
from backend.api.params import IdQuery, OptionalIdQuery
from backend.errors import responses
from backend.schemas.viewer import ViewerLink
from backend.services import episodes, registry
from backend.viewer import paths, tickets

router = APIRouter(prefix="/viewer", tags=["viewer"])


@router.get("/link", dependencies=[READ], response_model=ViewerLink, responses=responses(404))
def viewer_link(db: SessionDep, settings: SettingsDep, token: TokenDep, episode_id: IdQuery,
                model_id: OptionalIdQuery = None, compare_id: OptionalIdQuery = None) -> ViewerLink:
    """A link that opens the replay viewer on this episode (TD errors of ``model_id``, ``compare_id`` beside)."""
    for eid in (episode_id, compare_id):
        if eid is not None:
            episodes.get(db, eid)
    if model_id is not None:
        registry.get(db, model_id)
    return ViewerLink(url=paths.link(tickets.issue_ticket(settings, token), episode_id, model_id, compare_id),
                      expires_in_s=settings.viewer_ticket_ttl_s)
