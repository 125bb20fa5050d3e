"""Simulator throughput: env steps/s with binary observations on one core (random actions), for the
paper's observation and the target channel, and the time to generate datasets. Prints figures; asserts
nothing. Each figure is given twice: per second of wall time and per second of this process's CPU time
(the second is what to compare on a machine that other work shares).

    .venv/bin/python bench/sim.py            # OMP_NUM_THREADS=1, pinned to one core
"""

from __future__ import annotations

import os
import platform
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import casog.sim  # noqa: E402, F401
from casog.demos.generate import generate_dataset, generate_phantoms_dataset  # noqa: E402
from casog.sim import ENV_ID  # noqa: E402
from casog.sim.phantom import Phantom  # noqa: E402


def steps_per_second(env, n: int = 50_000) -> tuple[float, float]:
    """(steps per wall second, steps per CPU second) of ``n`` random actions, resetting at each end."""
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 10, n)
    env.reset(seed=0)
    t0, c0 = time.perf_counter(), time.process_time()
    for a in actions:
        _, _, term, trunc, _ = env.step(int(a))
        if term or trunc:
            env.reset()
    return n / (time.perf_counter() - t0), n / (time.process_time() - c0)


def timed(label: str, fn) -> None:
    t0, c0 = time.perf_counter(), time.process_time()
    fn()
    print(f"{label}: {time.perf_counter() - t0:.2f} s wall, {time.process_time() - c0:.2f} s CPU")


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            info = f.read()
        name = next(line.split(":", 1)[1].strip() for line in info.splitlines() if line.startswith("model name"))
        return f"{name} ({'AMX' if 'amx_tile' in info else 'no AMX'})"
    except (OSError, StopIteration):
        return platform.processor() or "unknown CPU"


def main() -> None:
    try:
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # one core
    except (AttributeError, OSError):
        pass
    print(f"{cpu_name()}, load average {os.getloadavg()[0]:.1f}")
    made = gym.make(ENV_ID)
    for label, env in (("gymnasium.make (checker + order wrappers)", made),
                       ("unwrapped GuidewireDeliveryEnv", made.unwrapped),
                       ("observation='target'", casog.sim.GuidewireDeliveryEnv(observation="target")),
                       ("a generated phantom (seed 900000)", casog.sim.GuidewireDeliveryEnv(Phantom.generate(900_000)))):
        wall, cpu = steps_per_second(env)
        print(f"env steps/s, {label:<42} {wall:>8,.0f} wall  {cpu:>8,.0f} CPU")
    with tempfile.TemporaryDirectory() as d:
        timed("default dataset (42 episodes) generated and written", lambda: generate_dataset(d, seed=0))
    with tempfile.TemporaryDirectory() as d:
        timed("4 generated phantoms x 42 episodes generated and written",
              lambda: generate_phantoms_dataset(d, 4, seed=0))


if __name__ == "__main__":
    main()
