"""Running one training job: the trainer is the ``casog`` CLI in a subprocess that this task watches.

While it runs the watcher sends heartbeats with the progress read from ``OUT/metrics.jsonl``, and stops
the trainer when the job is canceled, when another worker took the job over (our heartbeat went stale),
or when this worker shuts down (the job goes back to the queue and resumes with ``--resume``). After a
successful run: register the model version, evaluate it in the simulator (``casog eval``) and store the
per-step TD errors of the dataset's episodes with the model's π and greedy action at each step, which the
review compares with the recorded actions (``casog td``).

:func:`run_episode_td` is the second queue task: the TD errors (and π) of one closed autonomous delivery
for each model that served it, so the delivery is reviewed with its heatmap like a demonstration.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from backend import models
from backend.db import session_scope
from backend.services import datasets, episodes, jobs, phantoms, registry
from backend.storage import Storage, join
from casog.evaluate import dataset_phantoms, selection_suffix
from casog.sim.phantom import Phantom

if TYPE_CHECKING:
    from backend.runtime import Runtime

log = logging.getLogger("casog.worker")

METRICS_FILE = "metrics.jsonl"
SPEC_FILE = "run.json"
"""The job's run spec beside its run folder: what ``casog train --spec`` reads."""
MAX_METRICS_HISTORY = 1000
LOG_TAIL_CHARS = 4000
EPISODE_TD_TIMEOUT_S = 600.0


_INCARNATION = uuid.uuid4().hex[:8]
"""Tells this process from an earlier one with the same pid (a container restarted: pid 1 again)."""


def worker_id() -> str:
    """``host:pid:incarnation:thread`` — who runs a job, precise enough for :func:`worker_gone`."""
    return f"{socket.gethostname()}:{os.getpid()}:{_INCARNATION}:{threading.get_ident()}"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


def worker_gone(worker: str) -> bool:
    """True only when ``worker`` (a :func:`worker_id`) is certainly not running any more: a process of
    this host that no longer exists, or an earlier incarnation of this very pid. Another host's worker,
    or an id in another form, is never judged here (its heartbeat going stale is what tells)."""
    parts = worker.split(":")
    if len(parts) not in (3, 4) or parts[0] != socket.gethostname() or not parts[1].isdigit():
        return False
    pid = int(parts[1])
    if pid == os.getpid():
        return len(parts) == 4 and parts[2] != _INCARNATION
    return not _pid_alive(pid)


def train_command(trainer: list[str], spec: Path, data_dir: Path, out_dir: Path, resume: bool) -> list[str]:
    """``casog train --spec``: the job's run spec, written whole to ``spec`` (``TrainConfig.save``)."""
    return [*trainer, "train", "--spec", str(spec), "--data", str(data_dir), "--out", str(out_dir),
            *(["--resume"] if resume else [])]


def eval_command(trainer: list[str], model_dir: Path, episodes: int, seeds: list[int], plan: Path) -> list[str]:
    """``casog eval --plan PLAN``: the evaluations of ``plan`` (``eval_plan``) in one process, each writing
    a ``casog.evaluate.EvalReport`` to its ``json`` (a GPU worker evaluates on its GPU)."""
    return [*trainer, "eval", str(model_dir), "--n", str(episodes), "--seeds", ",".join(str(s) for s in seeds),
            "--device", "auto", "--plan", str(plan)]


def eval_plan(out: Path, episodes: int, selection: str = "greedy", phantoms: str | None = None,
              phantoms_from: Path | None = None) -> dict:
    """One entry of ``casog eval --plan``: ``selection``, how each action is picked from π
    (``casog.evaluate.SELECTIONS``); ``phantoms``: generated phantoms by seed (``held-out`` or ``3,7``),
    ``phantoms_from``: the phantoms of a dataset folder (each to each target its episodes went to),
    instead of the default phantom."""
    entry: dict = {"json": str(out), "n": episodes, "selection": selection}
    if phantoms is not None:
        entry["phantoms"] = phantoms
    if phantoms_from is not None:
        entry["phantoms_from"] = [str(phantoms_from)]
    return entry


def td_command(trainer: list[str], model_dir: Path, data_dir: Path, out: Path) -> list[str]:
    return [*trainer, "td", "--model", str(model_dir), "--data", str(data_dir), "--json", str(out)]


@dataclass
class _Progress:
    """The trainer's ``metrics.jsonl`` as it grows: the step of its last line against the spec's total."""

    path: Path
    total: int
    """``TrainConfig.total_steps`` of the job's run spec."""
    offset: int = 0
    history: list[dict] = field(default_factory=list)
    step: int = 0

    def read(self) -> bool:
        """Take in the complete new lines of the metrics file; true if there were any."""
        if not self.path.is_file():
            return False
        with self.path.open("rb") as f:
            f.seek(self.offset)
            chunk = f.read()
        end = chunk.rfind(b"\n")
        if end < 0:
            return False
        self.offset += end + 1
        changed = False
        for line in chunk[:end].splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if not isinstance(rec, dict):
                continue
            changed = True
            self.history.append(rec)
            if isinstance(rec.get("step"), int):
                self.step = rec["step"]
        del self.history[:-MAX_METRICS_HISTORY]
        return changed

    def values(self) -> dict:
        return {"current_step": self.step, "metrics": list(self.history), "total_steps": self.total,
                "progress": min(1.0, self.step / self.total)}


class _Stopped(Exception):
    def __init__(self, why: str):
        super().__init__(why)
        self.why = why  # canceled | lost | shutdown


def _die_with_parent() -> None:
    """In the child: be killed when the watching worker dies, so a re-queued job never runs twice."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass  # not Linux: a dead worker's trainer keeps running until it ends


def _terminate(proc: subprocess.Popen, grace_s: float = 10.0) -> None:
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    try:
        proc.wait(grace_s)
    except subprocess.TimeoutExpired:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait()


def _tail(path: Path) -> str:
    try:
        with path.open("rb") as f:
            f.seek(max(0, path.stat().st_size - LOG_TAIL_CHARS))
            return f.read().decode(errors="replace")
    except OSError:
        return ""


CHECKPOINT_DIR = "checkpoint"  # casog.train.checkpoint.CHECKPOINT_DIR, without importing torch here
CHECKPOINT_MARK = "state.json"
"""Written last of a checkpoint's files (``casog.train.checkpoint.save_checkpoint``): the set is complete
when it is the newest."""


class RunSync:
    """A job's run folder kept in the store, for workers that share no disk; nothing to do when the store
    is the local folder the trainer writes in.

    The checkpoint goes as a whole: its files to ``job-N/checkpoints/<step>/``, then the pointer
    ``job-N/checkpoint.json`` (one atomic put), so a worker killed mid-upload leaves the last complete one.
    The rest of the run folder (metrics, TensorBoard event files, the model at the end) goes to
    ``job-N/run/`` as it changes. :meth:`fetch` makes a fresh scratch folder the store's copy."""

    def __init__(self, store: Storage, name: str, out_dir: Path, interval_s: float):
        self.store, self.name, self.out = store, name, out_dir
        self.active = store.local_path(name) is None
        self.interval_s = interval_s
        self.seen: dict[str, tuple[int, int]] = {}
        self.step: int | None = None
        self.last = time.monotonic()

    def fetch(self) -> None:
        """Before training: the run folder as the store has it (nothing on a first attempt)."""
        if not self.active:
            return
        shutil.rmtree(self.out, ignore_errors=True)  # a scratch copy: the store is the truth
        self.store.download_prefix(join(self.name, "run"), self.out)
        try:
            self.step = int(json.loads(self.store.get(join(self.name, "checkpoint.json")))["step"])
        except FileNotFoundError:
            return
        self.store.download_prefix(join(self.name, "checkpoints", str(self.step)), self.out / CHECKPOINT_DIR)

    def maybe_push(self) -> None:
        if self.active and time.monotonic() - self.last >= self.interval_s:
            self.push()

    def push(self) -> None:
        if not self.active:
            return
        self.last = time.monotonic()
        self.store.upload_dir(self.out, join(self.name, "run"), self.seen, skip=(CHECKPOINT_DIR,))
        ck = self.out / CHECKPOINT_DIR
        files = sorted(p for p in ck.iterdir() if p.is_file() and not p.name.startswith(".")) if ck.is_dir() else []
        stamps = {p.name: (p.stat().st_mtime_ns, p.stat().st_size) for p in files}
        if CHECKPOINT_MARK not in stamps or any(t > stamps[CHECKPOINT_MARK] for t in stamps.values()):
            return  # none yet, or the next one is being written
        data = {p.name: p.read_bytes() for p in files}
        if {p.name: (p.stat().st_mtime_ns, p.stat().st_size) for p in files} != stamps:
            return  # replaced while read: next time
        step = int(json.loads(data[CHECKPOINT_MARK])["step"])
        if step == self.step:
            return
        for fname in sorted(data, key=lambda n: n == CHECKPOINT_MARK):
            self.store.put(join(self.name, "checkpoints", str(step), fname), data[fname])
        self.store.put(join(self.name, "checkpoint.json"), json.dumps({"step": step}).encode())
        if self.step is not None:
            for key in list(self.store.list(join(self.name, "checkpoints", str(self.step)) + "/")):
                self.store.delete(key)
        self.step = step

    def push_folder(self, work: Path) -> None:
        """After the job: the run folder and the job's own files (spec, logs, evaluation reports)."""
        if not self.active:
            return
        self.push()
        self.store.upload_dir(work, self.name, skip=("data", "run"))


def _watch(rt: Runtime, job_id: int, worker: str, cmd: list[str], log_path: Path, stop: threading.Event,
           stage: str, progress: _Progress | None = None, sync: RunSync | None = None) -> int:
    """Run ``cmd``, heartbeating (and copying the run folder to the store: ``sync``); returns its exit code,
    or raises :class:`_Stopped`."""
    log.info("job %s: %s", job_id, " ".join(cmd))
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with log_path.open("ab") as logf:
        logf.write(f"\n$ {' '.join(cmd)}\n".encode())
        logf.flush()
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        proc = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True, env=env, preexec_fn=_die_with_parent)
    interval = rt.settings.heartbeat_interval_s
    try:
        while True:
            deadline = time.monotonic() + interval
            while proc.poll() is None and time.monotonic() < deadline and not stop.is_set():
                time.sleep(0.05)
            rc = proc.poll()
            values: dict = {"stage": stage, "log_tail": _tail(log_path)}
            if progress is not None:
                progress.read()
                values.update(progress.values())
            with session_scope(rt.sessions) as db:
                ours, cancel = jobs.heartbeat(db, job_id, worker, **values)
            if sync is not None and ours:  # a job another worker took over is no longer ours to write
                sync.maybe_push()
            if rc is not None:
                return rc
            if cancel:
                raise _Stopped("canceled")
            if not ours:
                raise _Stopped("lost")
            if stop.is_set():
                raise _Stopped("shutdown")
    finally:
        _terminate(proc)


def run_job(rt: Runtime, job_id: int, stop: threading.Event, worker: str | None = None) -> None:
    """The queue task: claim the job, train, register, evaluate, store TD errors (``rt``: the Runtime)."""
    worker = worker or worker_id()
    with session_scope(rt.sessions) as db:
        if not jobs.claim(db, job_id, worker):
            log.info("job %s: not claimable (taken, canceled or finished)", job_id)
            return
        job = jobs.get(db, job_id)
        db.expunge(job)
    s = rt.settings
    name = f"job-{job_id}"
    work = rt.job_folder(name)  # the job folder itself on a local store; this machine's scratch otherwise
    data_dir, out_dir, log_path, spec_path = work / "data", work / "run", work / "train.log", work / SPEC_FILE
    trainer = s.resolved_trainer_command
    sync = RunSync(rt.work, name, out_dir, s.store_sync_interval_s)
    try:
        spec = jobs.run_spec(job)
        work.mkdir(parents=True, exist_ok=True)
        spec.save(spec_path)
        if not (work / "data.complete").exists():  # the dataset's episodes and phantoms, from the blob store
            with session_scope(rt.sessions) as db:
                datasets.export_folder(db, rt.blobs, job.dataset_id, data_dir)
            (work / "data.complete").touch()
        sync.fetch()  # a resumed job on another machine: its last checkpoint, from the store
        resume = out_dir.is_dir() and any(out_dir.iterdir())
        out_dir.mkdir(parents=True, exist_ok=True)
        t0 = time.monotonic()
        progress = _Progress(out_dir / METRICS_FILE, spec.total_steps)
        try:
            rc = _watch(rt, job_id, worker, train_command(trainer, spec_path, data_dir, out_dir, resume), log_path,
                        stop, "training", progress, sync)
        except _Stopped as e:
            if e.why != "lost":  # canceled or shut down: what it got to, for a worker elsewhere to resume from
                sync.push_folder(work)
            raise
        sync.push_folder(work)
        if rc != 0:
            with session_scope(rt.sessions) as db:
                jobs.finish(db, job_id, worker, "failed", f"trainer exited with code {rc}:\n{_tail(log_path)}")
            return
        hours = (time.monotonic() - t0) / 3600
        with session_scope(rt.sessions) as db:
            final = progress.history[-1] if progress.history else {}
            existing = jobs.model_id_of(db, job_id)  # registered by an attempt that died afterwards
            model = registry.get(db, existing) if existing is not None else registry.register(db, rt.blobs, rt.journal, out_dir, name=job.algorithm,
                                      algorithm=job.algorithm, job_id=job_id, dataset_id=job.dataset_id,
                                      metrics=final, training_hours=hours)
            model_id = model.id
            model_dir = registry.materialise(rt.blobs, model, rt.models_dir)
        try:
            warnings = _post_training(rt, job_id, worker, model_id, model_dir, data_dir, work, stop, hours)
        finally:
            sync.push_folder(work)  # the evaluation reports and logs beside the run
        with session_scope(rt.sessions) as db:
            jobs.finish(db, job_id, worker, "succeeded", "; ".join(warnings) or None, progress=1.0, stage="done")
    except _Stopped as e:
        with session_scope(rt.sessions) as db:
            if e.why == "canceled":
                jobs.finish(db, job_id, worker, "canceled", "canceled on request")
            elif e.why == "shutdown":
                # Dispatched again at once: on Redis another worker may take it now; the SQLite queue
                # keeps the task in its file, so the consumer after a restart (Ctrl-C, then `casog serve`)
                # resumes it right away instead of when the lost dispatch is noticed (stale_after_s).
                if jobs.release(db, job_id, worker, "worker shut down; re-queued to resume"):
                    rt.queue.enqueue(job_id)
        log.info("job %s stopped: %s", job_id, e.why)
    except Exception as e:
        log.exception("job %s failed", job_id)
        with session_scope(rt.sessions) as db:
            jobs.finish(db, job_id, worker, "failed", f"{type(e).__name__}: {e}")


def _post_training(rt: Runtime, job_id: int, worker: str, model_id: int, model_dir: Path, data_dir: Path,
                   work: Path, stop: threading.Event, hours: float) -> list[str]:
    """Evaluation and TD errors; a failure here leaves the model registered and is reported as a warning."""
    s = rt.settings
    trainer = s.resolved_trainer_command
    warnings = []
    # The default phantom and the dataset's own phantoms (seen: whatever they are, each to each target
    # its episodes went to; what a deployment is judged on by default), each with every selection; then,
    # greedy and if CASOG_EVAL_HELD_OUT, the held-out list no training set holds (unseen), side by side on
    # the models page. The seen set gets about as many deliveries as the default phantom's (at least one
    # per phantom, target and seed); a dataset of the default phantom to its own target alone has it
    # evaluated once (the same deliveries twice would say nothing new).
    runs = [(sel, None, None, s.eval_episodes, "default") for sel in s.eval_selections]
    try:
        goals = [(g.id, g.target_node) for g in dataset_phantoms(data_dir)]
    except (OSError, ValueError) as e:
        warnings.append(f"no evaluation on the dataset's phantoms: {e}")
    else:
        default = Phantom.default()
        if goals != [(default.id, default.target_node)]:
            runs += [(sel, None, data_dir, -(-s.eval_episodes // len(goals)), "seen") for sel in s.eval_selections]
    if s.eval_held_out:
        runs.append(("greedy", "held-out", None, s.resolved_eval_held_out_episodes, "held-out"))
    plan, named = [], []
    for selection, on, on_data, n, where in runs:
        name = "eval" + selection_suffix(selection) + ("" if where == "default" else f"-{where}")
        (work / f"{name}.json").unlink(missing_ok=True)  # a report is this attempt's, never an earlier one's
        plan.append(eval_plan(work / f"{name}.json", n, selection, on, on_data))
        named.append((name, selection, where))
    plan_path = work / "eval-plan.json"
    plan_path.write_text(json.dumps(plan, indent=1))
    # one process for them all: torch and the simulator start once (a smoke job's evaluations took four)
    rc = _watch(rt, job_id, worker, eval_command(trainer, model_dir, s.eval_episodes, s.eval_seeds, plan_path),
                work / "eval.log", stop, "evaluating")
    for name, selection, where in named:
        eval_json = work / f"{name}.json"
        if eval_json.is_file():
            result = json.loads(eval_json.read_text())
            result.setdefault("training_hours", hours)
            with session_scope(rt.sessions) as db:
                registry.add_evaluation(db, model_id, result)
        else:
            what = "evaluation" if selection == "greedy" else f"{selection} evaluation"
            what += "" if where == "default" else f" on the {where} phantoms"
            warnings.append(f"{what} failed (exit {rc}): {_tail(work / 'eval.log')[-500:]}")
    td_json = work / "td.json"
    rc = _watch(rt, job_id, worker, td_command(trainer, model_dir, data_dir, td_json), work / "td.log", stop, "td")
    if rc == 0 and td_json.is_file():
        warnings.extend(_store_td_output(rt, model_id, json.loads(td_json.read_text())))
    else:
        warnings.append(f"TD errors failed (exit {rc}): {_tail(work / 'td.log')[-500:]}")
    return warnings


def _store_td_output(rt: Runtime, model_id: int, out: dict) -> list[str]:
    """Store what the trainer's ``td`` wrote: TD errors (``"episodes"``; absent for a model without Q, and the
    whole file in the oldest format) and π with the greedy action (``"policy"``) with their agreement.
    Returns warnings: π that does not fit the episodes is not stored, and does not undo the TD errors."""
    warnings = []
    if "policy" not in out or "episodes" in out:
        with session_scope(rt.sessions) as db:
            registry.store_td_errors(db, model_id, out.get("episodes", out))
    if "policy" in out:
        try:
            with session_scope(rt.sessions) as db:
                registry.store_policy_actions(db, model_id, out["policy"])
        except ValueError as e:
            log.warning("model %s: π and greedy actions not stored: %s", model_id, e)
            warnings.append(f"π and greedy actions not stored: {e}"[:500])
    return warnings


def run_episode_td(rt: Runtime, episode_id: int, stop: threading.Event) -> None:
    """The queue task after a policy session closed: per-step TD errors of the episode for each model
    that served it (``meta["model_ids"]``), by the trainer's ``td`` command on a one-episode folder."""
    work = rt.job_folder(f"episode-{episode_id}-td-{uuid.uuid4().hex[:8]}")  # removed at the end
    data_dir = work / "data"
    trainer = rt.settings.resolved_trainer_command
    try:
        with session_scope(rt.sessions) as db:
            ep = db.get(models.Episode, episode_id)
            if ep is None:
                log.warning("episode %s: gone before its TD errors were computed", episode_id)
                return
            model_ids = [int(m) for m in (ep.meta or {}).get("model_ids", [])]
            data_dir.mkdir(parents=True)
            phantoms.load(db, rt.blobs, ep.phantom_id).save(data_dir / "phantoms")
            (data_dir / datasets.file_name(ep)).write_bytes(rt.blobs.get(ep.blob_key))
            model_dirs = {m: registry.materialise(rt.blobs, registry.get(db, m), rt.models_dir) for m in model_ids}
        for model_id, model_dir in model_dirs.items():
            out, log_path = work / f"td-{model_id}.json", work / f"td-{model_id}.log"
            rc = _run_quietly(td_command(trainer, model_dir, data_dir, out), log_path, stop, EPISODE_TD_TIMEOUT_S)
            if stop.is_set():
                rt.queue.enqueue_episode_td(episode_id)  # shut down midway: do it again after the restart
                return
            if rc != 0 or not out.is_file():
                log.warning("episode %s, model %s: TD errors failed (exit %s): %s", episode_id, model_id, rc,
                            _tail(log_path)[-500:])
                why = ("timed out" if rc is None else f"the trainer's td command exited with status {rc}")
                with session_scope(rt.sessions) as db:  # the page says so; the log above has the details
                    episodes.record_td_outcome(db, episode_id, model_id, f"{why} (the worker's log has its output)")
                continue
            _store_td_output(rt, model_id, json.loads(out.read_text()))
            with session_scope(rt.sessions) as db:
                episodes.record_td_outcome(db, episode_id, model_id, None)
            log.info("episode %s: TD errors and π of model %s stored", episode_id, model_id)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _run_quietly(cmd: list[str], log_path: Path, stop: threading.Event, timeout_s: float) -> int | None:
    """Run ``cmd`` with its output in ``log_path``; None when stopped or over ``timeout_s``."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with log_path.open("ab") as logf:
        proc = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True, env=dict(os.environ, PYTHONUNBUFFERED="1"),
                                preexec_fn=_die_with_parent)
    deadline = time.monotonic() + timeout_s
    try:
        while proc.poll() is None:
            if stop.is_set() or time.monotonic() > deadline:
                return None
            time.sleep(0.05)
        return proc.returncode
    finally:
        _terminate(proc)
