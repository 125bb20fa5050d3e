"""Everything one process of the service holds, built from settings: engine, sessions, storage (blobs, job
folders), blob journal, queue, policy server. The app, ``casog worker`` and tests each build their own (nothing at import time)."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from backend import models
from backend.blobs import BlobJournal, BlobStore
from backend.db import make_engine, make_session_factory
from backend.settings import Settings
from backend.storage import LocalStorage, Storage, open_storage


@dataclass
class Runtime:
    settings: Settings
    engine: Engine = field(init=False)
    sessions: sessionmaker[Session] = field(init=False)
    storage: Storage = field(init=False)
    """Everything kept: the data folder (``file://``, the default) or an object store (``s3://…``)."""
    blobs: BlobStore = field(init=False)
    journal: BlobJournal = field(init=False)
    work: Storage = field(init=False)
    """Job folders (``job-N/``: the dataset, the run folder with checkpoints and event files, logs)."""

    def __post_init__(self) -> None:
        s = self.settings
        s.data_dir.mkdir(parents=True, exist_ok=True)
        self.engine = make_engine(s.database_url)
        self.sessions = make_session_factory(self.engine)
        self.storage = open_storage(s.resolved_storage_url)
        local = s.is_local_storage
        self.blobs = BlobStore(LocalStorage(s.blob_dir) if local and s.blob_dir else self.storage.sub("blobs"))
        self.work = LocalStorage(s.work_dir) if local and s.work_dir else self.storage.sub("jobs")
        self.journal = BlobJournal(self.engine, models.blob_referenced)

    def job_folder(self, name: str) -> Path:
        """Where this process works on the job folder ``name`` (``job-3``): the folder itself on a local
        storage, a scratch folder of this machine's (synced with :meth:`Storage.upload_dir` and
        :meth:`Storage.download_prefix`) on an object store."""
        return self.work.local_path(name) or self.settings.resolved_scratch_dir / "jobs" / name

    @property
    def models_dir(self) -> Path:
        """Model folders materialised from the blob store for loading (this machine's cache; safe to delete)."""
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

    def recover(self, min_age_s: float = 0.0) -> list[str]:
        """Delete blobs of uploads and registrations that were killed before their commit (journal files of
        a deployment from before the journal moved into the database included)."""
        self.journal.adopt_files(self.settings.data_dir / "journals")
        return self.journal.recover(self.blobs, min_age_s)

    def close(self) -> None:
        if "recorder" in self.__dict__:
            self.recorder.close()  # the last served steps are stored
        if "queue" in self.__dict__:
            self.queue.close()
        self.engine.dispose()
