"""What ``casog serve`` does before it serves: ``startup`` (migrate, default phantom, journals, policy),
the optional demo seed and its training job, and the sign-in link's token — each once, in that order (the
seed and the token need the migrated database; the banner needs the token before uvicorn starts).

The app's lifespan then skips ``startup`` (``create_app(runtime=rt, started_up=True)``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import typer

if TYPE_CHECKING:
    from backend.runtime import Runtime

SIGN_IN_TOKEN_NAME = "sign-in link (casog serve)"
DEMO_DATASET = "synthetic volunteers (demo)"
"""The dataset ``seed_demo`` makes of the 42 demonstrations; the demo training job trains on it."""
DEMO_PRESET = "smoke"
"""The demo job's preset: the smallest (12 steps), so that TD errors are there soon after the first start (about
30 s of CPU in all; minutes when the two cores are busy). A model that shows the pipeline, not a policy: train
``cpu`` for that (docs/api.md, "The demo training job")."""


def prepare(rt: Runtime, *, seed: bool = False, demo_job: bool = True) -> str | None:
    """Run ``startup``, then ``seed_demo`` and ``queue_demo_job`` if ``seed`` (the job unless ``demo_job`` is
    false); return the sign-in token (``sign_in_token``)."""
    from backend.app import startup

    startup(rt)
    if seed:
        seed_demo(rt)
        if demo_job:
            queue_demo_job(rt)
    return sign_in_token(rt)


def sign_in_token(rt: Runtime) -> str | None:
    """The admin token of the sign-in link, as Jupyter prints one: with authentication on and no
    CASOG_ADMIN_TOKEN, the token kept in ``data_dir/signin.token`` (owner-only) while it is still valid,
    else a new one written there. ``None`` when authentication is off or CASOG_ADMIN_TOKEN is the way in."""
    from backend.errors import Unauthorized
    from backend.services import tokens
    from casog.files import atomic_write_text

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
    atomic_write_text(path, secret + "\n", mode=0o600)
    return secret


def seed_demo(rt: Runtime) -> None:
    """Generate the synthetic volunteers' demonstrations and store them, and the dataset ``DEMO_DATASET`` of
    them (idempotent: same content, and a dataset of that name is made only once). The episodes go to
    ``uploads.ingest_episodes`` as they are recorded: no file is written to be read back."""
    from backend.schemas.sessions import SessionCreate
    from backend.services import uploads
    from casog.data.episode import Episode
    from casog.demos.generate import volunteer_episodes
    from casog.sim.phantom import Phantom

    groups: dict[tuple[str, str], list[tuple[str, Episode]]] = {}
    for i, ep in enumerate(volunteer_episodes(seed=0, phantom=Phantom.default(), progress=True)):
        key = (str(ep.meta["operator_id"]), str(ep.meta["phantom_id"]))
        name = ep.meta.get("name") or f"ep{i:04d}"  # casog.data.dataset.write_dataset's file name
        groups.setdefault(key, []).append((f"{name}.npz", ep))
    s = rt.settings
    limits = uploads.Limits(s.max_episode_bytes, s.max_files_per_upload, s.max_upload_bytes)
    episode_ids: list[int] = []
    for (operator, phantom), named in sorted(groups.items()):
        with rt.sessions() as db:
            sess, created = uploads.ingest_episodes(db, rt.blobs, rt.journal,
                                                    SessionCreate(phantom_id=phantom, notes="synthetic volunteers"),
                                                    [ep for _, ep in named], [n for n, _ in named], limits)
            episode_ids += [e.id for e in sess.episodes]
            typer.echo(f"{operator}: session {sess.id} ({len(named)} episodes{'' if created else ', existed'})")
    _demo_dataset(rt, episode_ids)


def _demo_dataset(rt: Runtime, episode_ids: list[int]) -> None:
    from backend.errors import Conflict
    from backend.schemas.datasets import DatasetCreate
    from backend.services import datasets

    with rt.sessions() as db:
        if (ds := datasets.by_name(db, DEMO_DATASET)) is not None:
            typer.echo(f"dataset {ds.id} {DEMO_DATASET!r}: existed")
            return
        try:
            ds = datasets.create(db, DatasetCreate(name=DEMO_DATASET, episode_ids=episode_ids,
                                                   description="the 42 demonstrations of casog serve --seed-demo"))
        except Conflict:  # another process seeding at the same time made it
            return
        typer.echo(f"dataset {ds.id} {DEMO_DATASET!r}: {len(episode_ids)} episodes")


def queue_demo_job(rt: Runtime) -> int | None:
    """Queue one training job (CASOG, preset ``DEMO_PRESET``) on the demo dataset, so that the episode pages
    and the viewer have TD errors to show after the first start. Exactly once per database, however often
    ``casog serve --seed-demo`` starts: the job is queued by whoever freezes the demo dataset — a
    compare-and-set on ``frozen_at``, committed with the job row (``jobs.create`` freezes in the same
    transaction) — and a frozen dataset stays frozen and cannot be deleted. Returns the job's id, or
    ``None`` when it was queued before (or there is no demo dataset)."""
    from sqlalchemy import select, update

    from backend import models
    from backend.schemas.jobs import JobCreate
    from backend.services import datasets, jobs

    D, J = models.Dataset, models.TrainingJob
    with rt.sessions() as db:
        ds = datasets.by_name(db, DEMO_DATASET)
        if ds is None:
            return None
        if not db.execute(update(D).where(D.id == ds.id, D.frozen_at.is_(None))
                          .values(frozen_at=models.utcnow())).rowcount:
            db.rollback()
            first = db.scalar(select(J).where(J.dataset_id == ds.id).order_by(J.id).limit(1))
            typer.echo("demo training job: queued at the first start"
                       + (f" (job {first.id}, {first.status})" if first is not None else "") + "; not again")
            return None
        body = JobCreate(algorithm="casog", dataset_id=ds.id, preset=DEMO_PRESET, seed=0)
        job = jobs.create(db, body)
        job_id = job.id
    rt.queue.enqueue(job_id)  # if this fails the job stays queued and maintenance dispatches it later
    typer.echo(f"demo training job {job_id} queued (casog, preset {DEMO_PRESET}, dataset {DEMO_DATASET!r}): "
               "its TD errors colour the episode pages and the viewer once it finishes")
    return job_id
