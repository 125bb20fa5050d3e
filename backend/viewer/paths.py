"""The viewer's addresses: what a link, a page path and a websocket query preselect (episode A, the TD
model, episode B beside A).

Why the preselection sits in the path: viser's client opens its websocket at the page's address without
the query (``location.href`` minus ``?...``), and the server gives a client handle no request data. With
``/viewer/episode/N/model/M/`` the websocket comes to ``/viewer/episode/N/model/M``; the proxy forwards it
upstream as ``/?episode=N&model=M`` (:func:`upstream_query`), where the viewer reads it back
(:func:`query_preselect`, from ``app.connection_query``).
"""

from __future__ import annotations

from collections.abc import Mapping
from urllib.parse import urlencode

PREFIX = "/viewer"
"""Where the service serves the viewer (``backend.viewer.proxy``)."""
PRESELECT_KEYS = ("episode", "model", "compare")
"""What a viewer address may preselect: episode A, the TD model, episode B beside A."""


def preselect(values: Mapping[str, int | None]) -> dict[str, int]:
    """The preselection keys of ``values`` that are set, in ``PRESELECT_KEYS`` order."""
    return {k: int(v) for k in PRESELECT_KEYS if (v := values.get(k)) is not None}


def query_preselect(query: Mapping[str, str]) -> dict[str, int]:
    """The preselection in a query's parameters (``?episode=3&model=1``); anything else, or not a number, left out."""
    return {k: int(v) for k in PRESELECT_KEYS if (v := query.get(k)) is not None and v.isdigit()}


def preselect_path(values: Mapping[str, int | None]) -> str:
    """``{"episode": 3, "model": 1}`` → ``episode/3/model/1/`` (what follows ``/viewer/``)."""
    return "".join(f"{k}/{v}/" for k, v in preselect(values).items())


def parse_preselect_path(path: str) -> dict[str, int] | None:
    """The inverse of ``preselect_path``; None for a path that is not one (e.g. an asset's)."""
    parts = [p for p in path.split("/") if p]
    if len(parts) % 2:
        return None
    out: dict[str, int] = {}
    for k, v in zip(parts[::2], parts[1::2], strict=True):
        if k not in PRESELECT_KEYS or k in out or not v.isdigit():
            return None
        out[k] = int(v)
    return out


def upstream_query(values: Mapping[str, int]) -> str:
    """``?episode=3&model=1`` (empty without a preselection): how the proxy hands it to the viewer."""
    return f"?{urlencode(values)}" if values else ""


def link(ticket: str, episode_id: int, model_id: int | None, compare_id: int | None = None) -> str:
    """The address ``GET /api/v1/viewer/link`` answers: ``/viewer/?ticket=...&episode=N[&model=M][&compare=K]``."""
    q = {"ticket": ticket, **preselect({"episode": episode_id, "model": model_id, "compare": compare_id})}
    return f"{PREFIX}/?{urlencode(q)}"
