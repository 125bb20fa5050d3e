"""Simulator throughput: env steps/s with binary observations on one core, and the time to generate
the default dataset. Prints figures; asserts nothing.

    .venv/bin/python bench/sim.py
"""

from __future__ import annotations

import os
import tempfile
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import casog.sim  # noqa: E402, F401
from casog.demos.generate import generate_dataset  # noqa: E402
from casog.sim import ENV_ID  # noqa: E402


def steps_per_second(env, n: int = 50_000) -> float:
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 10, n)
    env.reset(seed=0)
    t0 = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(int(a))
        if term or trunc:
            env.reset()
    return n / (time.perf_counter() - t0)


def main() -> None:
    try:
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # one core
    except (AttributeError, OSError):
        pass
    made = gym.make(ENV_ID)
    print(f"env steps/s, gymnasium.make (checker + order wrappers): {steps_per_second(made):,.0f}")
    print(f"env steps/s, unwrapped GuidewireDeliveryEnv:          {steps_per_second(made.unwrapped):,.0f}")
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        generate_dataset(d, seed=0)
        print(f"default dataset (42 episodes) generated and written in {time.perf_counter() - t0:.2f} s")


if __name__ == "__main__":
    main()
