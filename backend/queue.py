"""Job dispatch through Huey: ``SqliteHuey`` (consumer thread inside ``casog serve``) by default,
``RedisHuey`` with ``casog worker`` processes in production. The queue carries only ids: training job
ids, and the episode ids of closed autonomous deliveries whose TD errors are to be computed."""

from __future__ import annotations

import logging
import threading
import time
from typing import TYPE_CHECKING

from huey import RedisHuey, SqliteHuey

from backend.db import session_scope

if TYPE_CHECKING:
    from backend.runtime import Runtime  # which imports this module

log = logging.getLogger("casog.queue")

JOURNAL_MIN_AGE_S = 600.0


class JobQueue:
    def __init__(self, rt: Runtime):
        self.rt = rt
        s = rt.settings
        url = s.queue_url or ""
        if url.startswith(("redis://", "rediss://", "unix://")):
            self.huey = RedisHuey(s.queue_name, url=url, results=False, utc=True)
            self.kind = "redis"
        else:
            path = url.removeprefix("sqlite:///") if url.startswith("sqlite:///") else str(s.data_dir / "queue.db")
            self.huey = SqliteHuey(s.queue_name, filename=path, results=False, utc=True)
            self.kind = "sqlite"
        self._task = self.huey.task(name="casog.run_job")(self._run_job)
        self._td_task = self.huey.task(name="casog.episode_td")(self._episode_td)
        self.stop_event = threading.Event()
        self._threads: list[threading.Thread] = []
        self._running: dict[int, str] = {}  # job id -> worker id, of the jobs this consumer runs now

    # ------------------------------------------------------------------ producer side
    def enqueue(self, job_id: int) -> None:
        self._task(job_id)

    def enqueue_episode_td(self, episode_id: int) -> None:
        """Queue the TD errors of an autonomous episode; a queue that is down only loses the heatmap."""
        try:
            self._td_task(episode_id)
        except Exception:  # the delivery is stored either way; its close must not fail here
            log.exception("episode %s: could not queue its TD errors", episode_id)

    def pending(self) -> int:
        return self.huey.pending_count()

    def ping(self) -> None:
        """Raise if the queue's storage is unreachable."""
        if self.kind == "redis":
            self.huey.storage.conn.ping()
        else:
            self.huey.pending_count()

    # ------------------------------------------------------------------ consumer side
    def _run_job(self, job_id: int) -> None:
        from backend.worker import run_job, worker_id

        worker = worker_id()
        self._running[job_id] = worker
        try:
            run_job(self.rt, job_id, self.stop_event, worker)
        finally:
            self._running.pop(job_id, None)

    def _episode_td(self, episode_id: int) -> None:
        from backend.worker import run_episode_td

        run_episode_td(self.rt, episode_id, self.stop_event)

    def recover_orphans(self) -> list[int]:
        """Jobs left running by a process of this machine that is gone (Ctrl-C'd or killed before it gave
        them back): re-queued and dispatched now, not after ``stale_after_s``. Runs first thing when a
        consumer starts, then with each maintenance. A job heartbeating within the last two intervals
        is left alone whatever its pid says (a worker in a pid namespace this process cannot see)."""
        import datetime as dt

        from backend import models
        from backend.services import jobs
        from backend.worker import worker_gone

        s = self.rt.settings
        before = models.utcnow() - dt.timedelta(seconds=2 * s.heartbeat_interval_s)
        with session_scope(self.rt.sessions) as db:
            ids = jobs.reap_orphans(db, worker_gone, before, s.max_attempts)
        for job_id in ids:
            log.warning("job %s: its worker process is gone; re-queued and dispatched again", job_id)
            self.enqueue(job_id)
        return ids

    def maintenance(self) -> None:
        """Re-queue jobs whose worker is gone or whose heartbeat is stale, and clean killed uploads' blobs."""
        from backend.services import jobs

        self.recover_orphans()
        with session_scope(self.rt.sessions) as db:
            ids = jobs.reap_stale(db, self.rt.settings.stale_after_s, self.rt.settings.max_attempts)
        for job_id in ids:
            log.warning("job %s: re-dispatching (stale heartbeat or lost dispatch)", job_id)
            self.enqueue(job_id)
        self.rt.recover(min_age_s=JOURNAL_MIN_AGE_S)

    def run_once(self) -> bool:
        """Execute one queued task if there is one; true if one ran."""
        task = self.huey.dequeue()
        if task is None:
            return False
        self.huey.execute(task)
        return True

    def run_forever(self, poll_s: float = 0.5, maintenance: bool = True) -> None:
        last = 0.0
        while not self.stop_event.is_set():
            try:
                if maintenance and time.monotonic() - last > self.rt.settings.maintenance_every_s:
                    last = time.monotonic()
                    self.maintenance()
                if not self.run_once() and self.kind == "sqlite":
                    self.stop_event.wait(poll_s)  # RedisHuey's dequeue already blocks
            except Exception:  # the loop must survive a bad task or a database hiccup
                log.exception("queue consumer error")
                self.stop_event.wait(poll_s)

    def start_consumer(self, workers: int = 1) -> None:
        self.stop_event.clear()
        for i in range(workers):
            t = threading.Thread(target=self.run_forever, kwargs={"maintenance": i == 0},
                                 name=f"casog-consumer-{i}", daemon=True)
            t.start()
            self._threads.append(t)

    def close(self, timeout: float = 30.0) -> None:
        """Stop the consumers: a running job's trainer is stopped and the job given back to the queue
        (dispatched again, to resume from its checkpoint). One still running after ``timeout`` is given
        back here, so a restart never waits for its heartbeat to go stale."""
        from backend.services import jobs

        self.stop_event.set()
        for t in self._threads:
            t.join(timeout)
        self._threads.clear()
        for job_id, worker in list(self._running.items()):
            try:
                with session_scope(self.rt.sessions) as db:
                    given_back = jobs.release(db, job_id, worker, "service shut down; re-queued to resume")
                if given_back:
                    self.enqueue(job_id)
            except Exception:  # shutting down: the next start finds it by its gone worker
                log.exception("job %s: could not give it back on shutdown", job_id)
