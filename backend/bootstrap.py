"""What ``casog serve`` does before it serves: ``startup`` (migrate, default phantom, journals, policy),
the optional demo seed, and the sign-in link's token — each once, in that order (the seed and the token
need the migrated database; the banner needs the token before uvicorn starts).

The app's lifespan then skips ``startup`` (``create_app(runtime=rt, started_up=True)``).
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

import typer

if TYPE_CHECKING:
    from backend.runtime import Runtime

SIGN_IN_TOKEN_NAME = "sign-in link (casog serve)"


def prepare(rt: Runtime, *, seed: bool = False) -> str | None:
    """Run ``startup``, then ``seed_demo`` if ``seed``; return the sign-in token (``sign_in_token``)."""
    from backend.app import startup

    startup(rt)
    if seed:
        seed_demo(rt)
    return sign_in_token(rt)


def sign_in_token(rt: Runtime) -> str | None:
    """The admin token of the sign-in link, as Jupyter prints one: with authentication on and no
    CASOG_ADMIN_TOKEN, the token kept in ``data_dir/signin.token`` (owner-only) while it is still valid,
    else a new one written there. ``None`` when authentication is off or CASOG_ADMIN_TOKEN is the way in."""
    from backend.errors import Unauthorized
    from backend.services import tokens

    s = rt.settings
    if not s.require_auth or s.admin_token is not None:
        return None
    path = s.data_dir / "signin.token"
    with rt.sessions() as db:
        if path.is_file():
            kept = path.read_text().strip()
            try:
                if tokens.ADMIN in tokens.authenticate(db, kept).scopes:
                    return kept
            except Unauthorized:
                pass  # revoked: make a new one
        secret = tokens.create(db, SIGN_IN_TOKEN_NAME, (tokens.ADMIN,))[1]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(secret + "\n")
    os.replace(tmp, path)
    return secret


def seed_demo(rt: Runtime) -> None:
    """Generate the synthetic volunteers' demonstrations and store them (idempotent: same content)."""
    import tempfile

    from backend.schemas import SessionCreate
    from backend.services import uploads
    from casog.data.episode import load_episode
    from casog.demos.generate import generate_dataset

    with tempfile.TemporaryDirectory() as tmp:
        paths = generate_dataset(tmp, seed=0, progress=True)
        groups: dict[tuple[str, str], list[uploads.UploadedFile]] = {}
        for p in paths:
            ep = load_episode(p)
            key = (str(ep.meta["operator_id"]), str(ep.meta["phantom_id"]))
            groups.setdefault(key, []).append(uploads.UploadedFile(p.name, p.read_bytes()))
        s = rt.settings
        limits = uploads.Limits(s.max_episode_bytes, s.max_files_per_upload, s.max_upload_bytes)
        for (operator, phantom), files in sorted(groups.items()):
            with rt.sessions() as db:
                sess, created = uploads.ingest_session(db, rt.blobs, rt.journal_dir,
                                                       SessionCreate(phantom_id=phantom, notes="synthetic volunteers"),
                                                       files, limits)
                typer.echo(f"{operator}: session {sess.id} ({len(files)} episodes{'' if created else ', existed'})")
