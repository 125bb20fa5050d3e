"""Starting the viewer process beside ``casog serve``, and making sure it ends with it (no viser import
here: the service process never loads it).

The viewer must not outlive ``casog serve`` however that ends — an orphan keeps serving every episode
and holds the port the next start needs. uvicorn handles SIGTERM and SIGINT itself and, once shut
down, raises the signal again with the handlers that were there before it started: with the default
one, SIGTERM ends the process at once and a ``finally`` around ``uvicorn.run`` never runs. So, four
layers, each enough for some ending:

1. :func:`stop_with_this_process`: handlers for SIGTERM, SIGINT and SIGHUP, installed before uvicorn
   starts (so uvicorn hands the re-raised signal to them), stop the child first and then do what the
   signal did before (end the process, or raise ``KeyboardInterrupt``); ``atexit`` stops it on a normal
   exit. :func:`stop` asks with SIGTERM and kills after ``grace_s``: a child that ignores SIGTERM, or
   hangs in its shutdown, is killed all the same.
2. ``PR_SET_PDEATHSIG`` (Linux): the kernel sends the child SIGTERM when ``casog serve`` dies, even by
   SIGKILL.
3. ``casog viewer --parent-pid``: the child checks twice a second that its parent is still the one
   that started it (covering a parent that died before the child could ask for 2., and other systems).
4. The child's own shutdown is bounded: ``backend.viewer.app.run`` exits hard ``STOP_GRACE_S`` after
   its stop signal if viser's shutdown hangs, and at once on a second signal.
"""

from __future__ import annotations

import atexit
import os
import signal
import subprocess
import sys
import threading
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from backend.settings import Settings

STOP_SIGNALS = tuple(getattr(signal, n) for n in ("SIGTERM", "SIGINT", "SIGHUP") if hasattr(signal, n))


def _die_with_parent() -> None:
    """In the child: be sent SIGTERM when ``casog serve`` dies, so no orphan keeps the viewer's port."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass  # not Linux: --parent-pid and stop() only


class ViewerStartError(RuntimeError):
    """The viewer process could not start, or something else answers on its port."""


def start(settings: Settings, timeout_s: float = 120.0, env: dict[str, str] | None = None) -> subprocess.Popen:
    """``casog viewer`` as a child process with this process's settings (``env``, default this
    process's environment, from which ``settings`` were built), returned once it answers on
    ``CASOG_VIEWER_HOST:PORT`` *as this deployment's viewer* (``identity.probe``).

    A viewer that cannot bind its port exits; that is an error here (:class:`ViewerStartError`) rather
    than a service that goes on advertising a port another instance's viewer holds. (Moving to a free
    port instead would silently break API processes that proxy to the configured one.)"""
    from backend.viewer import identity

    host, port = settings.viewer_host, settings.viewer_port
    proc = subprocess.Popen([sys.executable, "-m", "casog.cli", "viewer", "--host", host, "--port", str(port),
                             "--parent-pid", str(os.getpid())],
                            env=os.environ.copy() if env is None else env, preexec_fn=_die_with_parent)
    key, upstream = identity.instance_key(settings), settings.resolved_viewer_upstream
    deadline = time.monotonic() + timeout_s
    seen = "down"
    while True:
        rc = proc.poll()
        if rc is not None:
            held = " by another process (another `casog serve`?)" if seen == "foreign" else ""
            raise ViewerStartError(
                f"the replay viewer could not start on {host}:{port} (it exited with code {rc}; its message is "
                f"above): the port is taken{held} or unusable. Set CASOG_VIEWER_PORT to a free port, or run "
                "with --no-viewer and point CASOG_VIEWER_UPSTREAM at this deployment's viewer")
        seen = identity.probe(upstream, key, timeout_s=10.0)  # a busy machine answers slowly
        if seen == "ours":
            return proc
        if time.monotonic() > deadline:
            stop(proc)
            raise ViewerStartError(f"the replay viewer did not answer on {upstream} as this deployment's viewer "
                                   f"within {timeout_s:.0f} s (last probe: {seen})")
        time.sleep(0.2)


def stop(proc: subprocess.Popen, grace_s: float = 10.0) -> None:
    """SIGTERM, then SIGKILL after ``grace_s``; returns once the child is gone (reaped)."""
    if proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def stop_with_this_process(proc: subprocess.Popen, grace_s: float = 10.0,
                           signals: tuple[int, ...] = STOP_SIGNALS) -> None:
    """Stop ``proc`` (:func:`stop`) when this process ends: at exit, and on each of ``signals`` before
    what the signal did before this call (the default action, or Python's ``KeyboardInterrupt``).

    A signal this process ignores (``nohup`` ignores SIGHUP; a shell's background job, SIGINT) keeps being
    ignored, and the child keeps running with it: the service goes on, so its viewer must too.

    Call it from the main thread before ``uvicorn.run``: uvicorn saves these handlers, installs its own
    while it serves, and on shutdown restores these and raises the signal again."""
    busy = threading.Lock()  # stop() is not reentrant: a signal inside a stop under way leaves it to that one

    def stop_once() -> None:
        if busy.acquire(blocking=False):
            try:
                stop(proc, grace_s)
            finally:
                busy.release()

    atexit.register(stop_once)
    for sig in signals:
        previous = signal.getsignal(sig)
        if previous == signal.SIG_IGN:
            continue

        def handler(signum, frame, previous=previous):
            stop_once()
            if callable(previous):
                return previous(signum, frame)
            signal.signal(signum, signal.SIG_DFL)  # the default action: end this process by the signal
            signal.raise_signal(signum)
            return None

        try:
            signal.signal(sig, handler)
        except ValueError:  # not the main thread: atexit and PR_SET_PDEATHSIG remain
            break
