"""Starting the viewer process beside ``casog serve`` (no viser import here: the service process never
loads it)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from backend.settings import Settings


def _die_with_parent() -> None:
    """In the child: be killed when ``casog serve`` dies, so no orphan keeps the viewer's port."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass  # not Linux: stopped by stop() only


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
    proc = subprocess.Popen([sys.executable, "-m", "casog.cli", "viewer", "--host", host, "--port", str(port)],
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
    if proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
