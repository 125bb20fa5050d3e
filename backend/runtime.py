"""Everything one process of the service holds, built from settings: engine, sessions, blob store, queue,
policy server. The app, ``casog worker`` and tests each build their own (nothing at import time)."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from backend import models
from backend.blobs import LocalBlobStore, recover_journals
from backend.db import make_engine, make_session_factory
from backend.settings import Settings


@dataclass
class Runtime:
    settings: Settings
    engine: Engine = field(init=False)
    sessions: sessionmaker[Session] = field(init=False)
    blobs: LocalBlobStore = field(init=False)

    def __post_init__(self) -> None:
        self.settings.data_dir.mkdir(parents=True, exist_ok=True)
        self.engine = make_engine(self.settings.database_url)
        self.sessions = make_session_factory(self.engine)
        self.blobs = LocalBlobStore(self.settings.resolved_blob_dir)

    @property
    def journal_dir(self) -> Path:
        return self.settings.data_dir / "journals"

    @property
    def models_dir(self) -> Path:
        """Model folders materialised from the blob store for loading (a cache; safe to delete)."""
        return self.settings.data_dir / "models"

    @cached_property
    def queue(self):  # -> backend.queue.JobQueue
        from backend.queue import JobQueue

        return JobQueue(self)

    @cached_property
    def policy(self):  # -> backend.policy.PolicyServer
        from backend.policy import PolicyServer

        return PolicyServer(self)

    @cached_property
    def ingest_slots(self) -> threading.BoundedSemaphore:
        """Uploads validated and stored at once by this process: one. Their work (unpacking, hashing,
        building rows) holds the GIL; four at once starved ``/act``'s threads of it, one keeps the upload
        throughput of a 2-core machine and leaves control its turn."""
        return threading.BoundedSemaphore(1)

    @cached_property
    def recorder(self):  # -> backend.services.step_recorder.StepRecorder
        """The policy sessions this process serves: o_{t-1}, a_{t-1} and the served steps, written to the
        database by a background thread (checked against it on every request)."""
        from backend.services.step_recorder import StepRecorder

        return StepRecorder(self.sessions)

    def blob_referenced(self, key: str) -> bool:
        with self.sessions() as db:
            return models.blob_referenced(db, key)

    def recover(self, min_age_s: float = 0.0) -> list[str]:
        """Delete blobs of uploads and registrations that were killed before their commit."""
        return recover_journals(self.blobs, self.journal_dir, self.blob_referenced, min_age_s)

    def close(self) -> None:
        if "recorder" in self.__dict__:
            self.recorder.close()  # the last served steps are stored
        if "queue" in self.__dict__:
            self.queue.close()
        self.engine.dispose()
