"""Browser teleoperation over real HTTP: prints figures, asserts nothing.

    .venv/bin/python bench/teleop.py [--requests 30]

The server is stateless: every ``POST /api/v1/teleop/step`` replays the delivery from its seed through
all actions so far and renders the camera frame. This prints the latency of one step request (p50/p99)
at several delivery lengths, and of ``/teleop/save``, against a service started with uvicorn on SQLite
(as ``casog serve``). The page polls the gamepad once per 0.5 s control period: a step must answer
well within that.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._service import percentile, running_service, service_env  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--requests", type=int, default=30, help="requests per delivery length")
    a = p.parse_args()

    import httpx

    with tempfile.TemporaryDirectory() as tmp:
        env = service_env(Path(tmp) / "data")
        with running_service(env, Path(tmp) / "serve.log") as url, httpx.Client(base_url=url, timeout=30) as http:
            # a delivery that stays in the vessel: forward steps until the env would end it
            actions: list[int] = []
            while len(actions) < 200:
                r = http.post("/api/v1/teleop/step", json={"phantom_id": "default", "seed": 3, "actions": actions,
                                                           "action": 0}).json()
                if r["done"]:
                    break
                actions = r["actions"]
            print(f"teleop step latency over HTTP (replay from the seed + render + PNG), {a.requests} requests each")
            print("| actions so far | p50 ms | p99 ms |")
            print("|---|---|---|")
            for n in sorted({0, 10, len(actions) // 2, len(actions)}):
                body = {"phantom_id": "default", "seed": 3, "actions": actions[:n], "action": 0}
                lat = []
                for _ in range(a.requests):
                    t0 = time.perf_counter()
                    r = http.post("/api/v1/teleop/step", json=body)
                    lat.append((time.perf_counter() - t0) * 1000)
                    assert r.status_code == 200, r.text
                print(f"| {n} | {percentile(lat, 50):.1f} | {percentile(lat, 99):.1f} |")
            lat = []
            for i in range(min(a.requests, 10)):
                t0 = time.perf_counter()
                r = http.post("/api/v1/teleop/save", json={"phantom_id": "default", "seed": 100 + i,
                                                           "actions": actions[:20], "operator_id": "bench"})
                lat.append((time.perf_counter() - t0) * 1000)
                assert r.status_code == 201, r.text
            print(f"save (20 steps, replay + store): p50 {percentile(lat, 50):.1f} ms, p99 {percentile(lat, 99):.1f} ms")


if __name__ == "__main__":
    main()
