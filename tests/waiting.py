"""Waiting in tests: on the thing waited for (polled, where the API offers nothing to block on), with a
bound that only catches a hang — never a deadline that a busy machine can miss.

A test asserts behaviour, not speed: a job that succeeds after ten minutes on a machine shared by five
processes has still succeeded. The bound is there so that a hung job fails the test instead of the CI
run; it is far above what any of these waits needs (seconds to a few minutes), and a test that hits it
says so in words.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")

HANG_BOUND_S = 900.0
"""How long a wait may take before the test calls it a hang (a bound, not an expected time)."""

HANG_BOUND_MS = int(HANG_BOUND_S * 1000)
"""The same, for Playwright's ``expect(..., timeout=)``."""


def wait_until(what: str, check: Callable[[], T], bound_s: float = HANG_BOUND_S, every: float = 0.2) -> T:
    """Poll ``check()`` every ``every`` seconds until it returns something truthy, and return that.

    Fails with ``what`` and the last value after ``bound_s`` (a hang, not slowness)."""
    start = time.monotonic()
    while True:
        value = check()
        if value:
            return value
        if time.monotonic() - start > bound_s:
            raise AssertionError(f"still waiting for {what} after {bound_s:.0f} s (a hang bound); last: {value!r}")
        time.sleep(every)


def wait_steady(what: str, read: Callable[[], T], every: float = 0.25, bound_s: float = HANG_BOUND_S) -> T:
    """Read ``read()`` every ``every`` seconds until it gives something truthy twice running, the same both
    times (an animation, a scroll snap or a camera come to rest), and return it. Fails with ``what`` after
    ``bound_s`` (a hang bound, as :func:`wait_until`)."""
    start, last = time.monotonic(), None
    while True:
        value = read()
        if value and value == last:
            return value
        if time.monotonic() - start > bound_s:
            raise AssertionError(f"{what} never came to rest in {bound_s:.0f} s (a hang bound); last: {value!r}")
        last = value
        time.sleep(every)
