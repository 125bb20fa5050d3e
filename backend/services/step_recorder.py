"""The served steps of open deliveries, kept in this process and written to the database in batches
(:class:`StepRecorder`): o_{t-1}, a_{t-1} per delivery, and the compare-and-set on ``n_steps`` that keeps
one stored step t however many processes serve a delivery."""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from sqlalchemy import bindparam, insert, select, update
from sqlalchemy.orm import Session, sessionmaker

from backend import models
from backend.errors import Conflict, InvalidInput, NotFound
from backend.policy import Loaded, check_answer
from backend.services.frames import Observation, pack_mask, unpack_mask
from casog.sim.actions import ACTION_NAMES, START_ACTION
from casog.sim.observation import target_mask

log = logging.getLogger("casog.policy")


# Core statements of a step, built once (the ORM's unit of work and statement building cost more than
# the SQL itself at 2 Hz per robot).
_SESSIONS = models.PolicySession.__table__
_STEPS = models.PolicyStep.__table__
_READ_SESSION = select(_SESSIONS.c.n_steps, _SESSIONS.c.status, _SESSIONS.c.token_id, _SESSIONS.c.target_x,
                       _SESSIONS.c.target_y).where(_SESSIONS.c.id == bindparam("sid"))
_READ_STEP = select(_STEPS.c.action, _STEPS.c.height, _STEPS.c.width, _STEPS.c.vessel_packed,
                    _STEPS.c.wire_packed).where(_STEPS.c.session_id == bindparam("sid"), _STEPS.c.t == bindparam("t"))
_CLAIM = (update(_SESSIONS).where(_SESSIONS.c.id == bindparam("sid"), _SESSIONS.c.n_steps == bindparam("t"),
                                  _SESSIONS.c.status == "open")
          .values(n_steps=bindparam("next_t")))
_RECORD = insert(_STEPS)


def _previous(db: Session, session_id: str, t: int) -> tuple[np.ndarray, int] | None:
    row = db.connection().execute(_READ_STEP, {"sid": session_id, "t": t - 1}).first()
    if row is None:
        return None
    action, h, w, vessel, wire = row
    return np.stack([unpack_mask(vessel, h, w), unpack_mask(wire, h, w)]).astype(np.uint8), action


def _goal(shape: tuple[int, int], x: float | None, y: float | None) -> np.ndarray:
    """(1, H, W) uint8: the target channel of a session going to (x, y) (``casog.sim.observation``)."""
    if x is None or y is None:
        raise InvalidInput("the serving model sees the target marked on the roadmap, and this session has none: "
                           "open it with a phantom_id (and a target, or the phantom's own is used)", field="target")
    return target_mask(shape, (x, y)).astype(np.uint8)[None]


@dataclass
class _Delivery:
    """What this process knows of one open delivery."""

    t: int
    """The next step's index: steps 0..t-1 are answered (recorded, or pending in this process)."""
    stored: int
    """``n_steps`` as the database has it after this process's last flush of the delivery."""
    prev: tuple[np.ndarray, int] | None
    """o_{t-1}, a_{t-1}."""
    flushing: int = 0
    """Steps of this delivery in a flush under way (the database may hold ``stored`` or ``stored + flushing``)."""
    busy: bool = False
    """A request of this delivery is being answered (a second one at once is 409)."""
    sealed: bool = False
    """Being closed: no further step."""


class StepRecorder:
    """Served steps kept in memory and written by a background thread in batches, so that ``/act`` never
    waits on the database's write lock (on SQLite an upload holds it for a whole session's rows).

    The answer to step t is returned once the step is in memory; the writer commits every pending step
    within ``interval_s`` (each batch one transaction). The compare-and-set on ``n_steps`` is kept, in
    two places: a request claims step t of a delivery in memory (a concurrent request of the same
    delivery gets 409), and each flush claims its steps in the database (``n_steps`` from what this
    process last stored to that plus the batch, only while the session is open), so two processes never
    both store a step t. Each request still reads the session row (a read: it never waits on a writer,
    WAL on SQLite): a delivery that another process answered or closed meanwhile is reloaded from the
    database or refused, as before. API processes can take turns on a delivery at the control period
    (0.5 s), far above the flush interval; a step answered by two processes within one interval is stored
    once, and the other process's copy is counted in :attr:`lost` and logged.

    :meth:`flush` is what ``close`` calls first: nothing served is missing from the stored episode. A
    flush that fails (database down, lock timeout) puts its steps back and is retried; only the end of
    the process loses what was pending (at most ``interval_s`` of steps, or the time the database was
    unreachable).
    """

    def __init__(self, sessions: sessionmaker, interval_s: float = 0.05, size: int = 4096):
        self.sessions = sessions
        self.interval_s = interval_s
        self.size = size
        self.lost = 0
        self._deliveries: OrderedDict[str, _Delivery] = OrderedDict()
        self._pending: list[dict] = []
        self._lock = threading.Lock()
        self._flush_lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------------------ the request path

    def act(self, db: Session, loaded: Loaded, session_id: str, obs: Observation, torque_threshold: float,
            retract_action: int, started: float, may: Callable[[int | None], bool] | None = None) -> dict:
        """One control step: the policy's action (or a retract on a torque alarm), recorded (pending).
        ``may(owner)``: whether the caller may act on a session opened by token ``owner`` (no: 404, as for
        an unknown id); None: anyone may."""
        row = db.connection().execute(_READ_SESSION, {"sid": session_id}).first()
        if row is None or (may is not None and not may(row[2])):
            raise NotFound(f"policy session {session_id} not found")
        n_steps, status, _, target_x, target_y = row
        if status != "open":
            self.forget(session_id)
            raise Conflict(f"policy session {session_id} is {status}")
        if obs.vessel.shape != loaded.shape:
            raise InvalidInput(f"observation {obs.vessel.shape} does not match the model's {loaded.shape}",
                               field="observation")
        d = self._claim(db, session_id, n_steps)
        try:
            t = d.t
            x = obs.stacked()
            prev_obs, prev_action = d.prev if d.prev is not None else (x, START_ACTION)  # o_{-1} = o_0
            seen, prev_seen = x, prev_obs
            if loaded.observation == "target":  # the target marked on the roadmap: the session's, never the camera's
                goal = _goal(x.shape[1:], target_x, target_y)
                seen, prev_seen = np.concatenate([x, goal]), np.concatenate([prev_obs, goal])
            t_inf = time.perf_counter()
            action, probs = check_answer(*loaded.policy.act(seen, prev_seen, prev_action))
            inference_ms = (time.perf_counter() - t_inf) * 1000
        except BaseException:
            with self._lock:
                d.busy = False
            raise
        safety = obs.torque >= torque_threshold
        reason = None
        if safety:
            action = retract_action
            reason = f"torque {obs.torque:.3f} >= threshold {torque_threshold:.3f}: retract"
        server_ms = (time.perf_counter() - started) * 1000
        step = {"session_id": session_id, "t": t, "model_id": loaded.model_id, "action": action, "probs": probs,
                "torque": obs.torque, "safety": safety, "height": x.shape[1], "width": x.shape[2],
                "vessel_packed": pack_mask(obs.vessel), "wire_packed": pack_mask(obs.wire),
                "tip_x": obs.tip[0] if obs.tip else None, "tip_y": obs.tip[1] if obs.tip else None,
                "server_ms": server_ms, "created_at": models.utcnow()}
        binary = obs.vessel.dtype == bool and obs.wire.dtype == bool  # as a read of the step gives it: 0/1
        with self._lock:
            self._pending.append(step)
            d.t, d.prev, d.busy = t + 1, (x if binary else (x != 0).astype(np.uint8), action), False
        self._start()
        self._wake.set()
        return {"session_id": session_id, "t": t, "action": action, "action_name": ACTION_NAMES[action],
                "probs": probs, "model_id": loaded.model_id, "model_version": loaded.label,
                "selection": loaded.selection, "safety": safety,
                "safety_reason": reason, "server_ms": server_ms, "inference_ms": inference_ms}

    def _claim(self, db: Session, session_id: str, n_steps: int) -> _Delivery:
        """This process's delivery, checked against the session row just read; marked busy."""
        with self._lock:
            d = self._deliveries.get(session_id)
            # A count below what this process stored is a read taken before its own flush committed;
            # only a count beyond it says that another process answered steps meanwhile.
            if d is not None and n_steps > d.stored + d.flushing:
                if d.t > d.stored + d.flushing:  # our pending steps lost the race to another process
                    log.error("policy session %s: another process answered steps %d.. while this one had "
                              "steps up to %d pending; those will not be stored", session_id, n_steps, d.t - 1)
                    mine = [s for s in self._pending if s["session_id"] == session_id]
                    self._pending = [s for s in self._pending if s["session_id"] != session_id]
                    self.lost += len(mine)
                d = None  # answered elsewhere meanwhile: the database knows better
            if d is not None:
                if d.busy or d.sealed:
                    raise Conflict("another step of this session is being answered (or it is being closed); "
                                   "send steps one at a time")
                d.busy = True
                self._deliveries.move_to_end(session_id)
                return d
        prev = _previous(db, session_id, n_steps) if n_steps else None
        with self._lock:
            cur = self._deliveries.get(session_id)
            if cur is not None and (cur.busy or cur.sealed):
                raise Conflict("another step of this session was answered concurrently; send steps one at a time")
            d = _Delivery(t=n_steps, stored=n_steps, prev=prev, busy=True)
            self._deliveries[session_id] = d
            self._evict()
            return d

    def _evict(self) -> None:
        """Keep at most ``size`` deliveries, dropping the least recent with nothing pending (under the lock)."""
        if len(self._deliveries) <= self.size:
            return
        for sid in list(self._deliveries):
            d = self._deliveries[sid]
            if not d.busy and d.t == d.stored and not d.flushing:
                del self._deliveries[sid]
                if len(self._deliveries) <= self.size:
                    return

    def n_steps(self, session_id: str) -> int | None:
        """Steps answered by this process (pending included), when it holds the delivery."""
        with self._lock:
            d = self._deliveries.get(session_id)
            return d.t if d is not None else None

    def seal(self, session_id: str, sealed: bool = True) -> None:
        """No further step of this delivery (it is being closed); ``sealed=False`` undoes it."""
        with self._lock:
            d = self._deliveries.get(session_id)
            if d is not None:
                if sealed and d.busy:
                    raise Conflict("a step of this session is being answered; close it after the answer")
                d.sealed = sealed

    def forget(self, session_id: str) -> None:
        with self._lock:
            self._deliveries.pop(session_id, None)

    def __len__(self) -> int:
        return len(self._deliveries)

    # ----------------------------------------------------------------------------------- the writer

    def flush(self, raise_errors: bool = False) -> int:
        """Commit every pending step now (in one transaction); returns how many were stored."""
        with self._flush_lock:
            with self._lock:
                batch, self._pending = self._pending, []
                runs: dict[str, list[dict]] = {}
                for step in batch:
                    runs.setdefault(step["session_id"], []).append(step)
                for sid, steps in runs.items():
                    if (d := self._deliveries.get(sid)) is not None:
                        d.flushing = len(steps)
            if not batch:
                return 0
            stored, refused = [], []
            try:
                with self.sessions() as db:
                    conn = db.connection()
                    for sid, steps in runs.items():
                        first = steps[0]["t"]
                        if conn.execute(_CLAIM, {"sid": sid, "t": first, "next_t": first + len(steps)}).rowcount:
                            conn.execute(_RECORD, steps)
                            stored.append(sid)
                        else:
                            refused.append(sid)
                    db.commit()
            except BaseException:
                with self._lock:  # nothing is lost: the steps go back, first, for the next flush
                    self._pending = batch + self._pending
                    for sid in runs:
                        if (d := self._deliveries.get(sid)) is not None:
                            d.flushing = 0
                if raise_errors:
                    raise
                log.exception("storing %d policy steps failed; retrying", len(batch))
                return 0
            with self._lock:
                for sid in stored:
                    if (d := self._deliveries.get(sid)) is not None:
                        d.stored, d.flushing = runs[sid][-1]["t"] + 1, 0
                for sid in refused:  # closed or answered by another process meanwhile
                    later = [s for s in self._pending if s["session_id"] == sid]
                    self._pending = [s for s in self._pending if s["session_id"] != sid]
                    self.lost += len(runs[sid]) + len(later)
                    self._deliveries.pop(sid, None)
                    log.error("policy session %s: steps %d..%d not stored (closed, or answered by another "
                              "process meanwhile)", sid, runs[sid][0]["t"], runs[sid][-1]["t"] + len(later))
            return len(batch) - sum(len(runs[s]) for s in refused)

    def _start(self) -> None:
        if self._thread is None:
            with self._lock:
                if self._thread is None:
                    self._thread = threading.Thread(target=self._run, name="policy-step-writer", daemon=True)
                    self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(1.0)
            self._wake.clear()
            time.sleep(self.interval_s)  # gather the steps of a few robots into one transaction
            try:
                self.flush()
            except Exception:  # noqa: BLE001 - flush logs; the writer must outlive any one failure
                time.sleep(self.interval_s)

    def close(self) -> None:
        """Stop the writer after a last flush."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
        self.flush()
