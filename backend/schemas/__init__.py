"""Request (``...Create``) and response (``...Public``) bodies, one module per resource as in
``backend/api/routes/`` (``common``: the field types and bodies they share); ORM rows never leave the
service as they are. Import from the resource's module: ``from backend.schemas.episodes import EpisodePublic``."""
