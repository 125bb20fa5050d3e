"""How long reading an outside dataset through a mapping takes (docs/interchange.md): Minari datasets
recorded by minari's DataCollector around the simulator (masks; camera frames, JPEG-encoded by minari's
default) and LeRobot v3 folders (wire mask and camera frames as PNG), N random deliveries each.

    PYTHONPATH=. python bench/outside_import.py [--episodes 20] [--repeat 3]

Prints the best of --repeat reads per dataset (``read_dataset(..., mapping=...)``: parse, decode,
preprocess, tips, rewards), and the steps. DataCollector needs jax (the dev extra)."""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from casog.data.interchange import read_dataset  # noqa: E402
from tests.outside_data import collect_minari, rollouts, write_lerobot_v3  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    warnings.filterwarnings("ignore")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        collect_minari(root / "mm", "lab/g/masks-v0", args.episodes, seed=1)
        collect_minari(root / "mc", "lab/g/camera-v0", args.episodes, seed=1, camera=True)
        write_lerobot_v3(root / "lr", rollouts(args.episodes, seed=1, frames=True))
        cases = [("minari masks", root / "mm", "minari", {"phantom": "default",
                                                          "wire": {"key": "observations", "channel": 1}}),
                 ("minari camera (JPEG)", root / "mc", "minari", {"phantom": "default", "image": "observations"}),
                 ("lerobot wire (PNG)", root / "lr", "lerobot", {"phantom": "default", "wire": {
                     "key": "observation.images.wire", "channel": 0}}),
                 ("lerobot camera (PNG)", root / "lr", "lerobot", {"phantom": "default",
                                                                   "image": "observation.images.top"})]
        print(f"load average {os.getloadavg()[0]:.1f}")
        for name, src, fmt, mapping in cases:
            times = []
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                ds = read_dataset(src, fmt, mapping=mapping)
                times.append(time.perf_counter() - t0)
            best = min(times)
            print(f"{name}: {len(ds.episodes)} episodes, {ds.n_steps} steps, best of {args.repeat} {best:.2f} s "
                  f"({1000 * best / ds.n_steps:.1f} ms a step)")


if __name__ == "__main__":
    main()
