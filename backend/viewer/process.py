"""Starting the viewer process beside ``casog serve`` (no viser import here: the service process never
loads it)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys


def _die_with_parent() -> None:
    """In the child: be killed when ``casog serve`` dies, so no orphan keeps the viewer's port."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass  # not Linux: stopped by stop() only


def start(host: str, port: int) -> subprocess.Popen:
    """``casog viewer --host HOST --port PORT`` as a child process with this process's settings (env)."""
    return subprocess.Popen([sys.executable, "-m", "casog.cli", "viewer", "--host", host, "--port", str(port)],
                            env=os.environ.copy(), preexec_fn=_die_with_parent)


def stop(proc: subprocess.Popen, grace_s: float = 10.0) -> None:
    if proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
