"""Policy endpoint latency over real HTTP: prints figures, asserts nothing.

    .venv/bin/python bench/policy.py [--requests 300] [--clients 1,8] [--threads 1] [--rounds 5]

A CASOG model with the full 140×140 network (``smoke`` preset, ``net.downsample=1``, ``net.hidden=256``)
is trained for a few steps on the default synthetic dataset, registered and deployed on a service
started with uvicorn on a free port (SQLite, as ``casog serve``). Then, per number of concurrent clients
(each its own delivery and keep-alive connection, sending packed masks as a bridge does): p50/p99
latency seen by the client, requests/s, and the server's own ``server_ms``/``inference_ms``; one client
also with a PNG camera frame. Beside it: in-process ``policy.act`` for the same network (a hot loop).

The one-client packed-mask run and the in-process loop alternate in ``--rounds`` rounds (each a share
of ``--requests``), so that both see the same state of the machine: on a shared 2-core VM the speed of
the CPU drifts by tens of percent from one minute to the next, which made a ratio of two runs minutes
apart mean little. The last line also gives the endpoint's overhead, HTTP p50 minus the server's own
inference p50.

Targets on a 2-core CPU: p99 ≤ 25 ms with one client; HTTP p50 ≤ 2× in-process p50. The clients run
in this process and share the CPU with the server.
"""

from __future__ import annotations

import argparse
import base64
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._service import percentile, running_service, service_env, settings_for  # noqa: E402


def train_model(data_dir: Path, out: Path) -> Path:
    from casog.train import make_config, train

    # eval_every beyond the run: the dataset TD passes at full resolution would take most of the time
    cfg = make_config("casog", "smoke", {"net.downsample": 1, "net.hidden": 256, "eval_every": 10**6}, seed=0)
    assert cfg.net.input_shape == (140, 140) and cfg.net.hidden == 256  # the paper's network, not smoke's
    train(cfg, data_dir, out, progress=False)
    return out


def observations(data_dir: Path, n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(vessel, wire) masks of real dataset steps, to send in turn."""
    from casog.data import load_dataset

    ds = load_dataset(data_dir)
    out = []
    for ep in ds.episodes:
        vessel = ds.phantoms[ep.meta["phantom_id"]].vessel_mask
        for t in range(ep.length + 1):
            out.append((vessel, ep.wire[t]))
            if len(out) == n:
                return out
    return out


def packed_body(vessel: np.ndarray, wire: np.ndarray) -> dict:
    enc = lambda m: base64.b64encode(np.packbits(m.reshape(-1).astype(bool)).tobytes()).decode()  # noqa: E731
    h, w = wire.shape
    return {"height": h, "width": w, "vessel_packed": enc(vessel), "wire_packed": enc(wire), "torque": 0.1}


def client_run(url: str, bodies: list[dict] | None, png: bytes | None, n: int, out: dict, key: int,
               start: threading.Barrier) -> None:
    import httpx

    lat, server_ms, inf_ms, errors = [], [], [], 0
    with httpx.Client(base_url=url, timeout=30) as http:
        sid = http.post("/api/v1/policy/sessions", json={}).json()["id"]
        start.wait()
        for i in range(n):
            t0 = time.perf_counter()
            if png is not None:
                r = http.post(f"/api/v1/policy/sessions/{sid}/act", params={"torque": 0.1}, content=png,
                              headers={"Content-Type": "image/png"})
            else:
                r = http.post(f"/api/v1/policy/sessions/{sid}/act", json=bodies[i % len(bodies)])
            lat.append((time.perf_counter() - t0) * 1000)
            if r.status_code != 200:
                errors += 1
                continue
            a = r.json()
            server_ms.append(a["server_ms"])
            inf_ms.append(a["inference_ms"])
    out[key] = (lat, server_ms, inf_ms, errors)


def http_run(url: str, clients: int, n: int, bodies: list[dict] | None = None, png: bytes | None = None) -> dict:
    out: dict = {}
    start = threading.Barrier(clients + 1)
    threads = [threading.Thread(target=client_run, args=(url, bodies, png, n, out, k, start)) for k in range(clients)]
    for t in threads:
        t.start()
    start.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    return summary(clients, [x for v in out.values() for x in v[0]], [x for v in out.values() for x in v[1]],
                   [x for v in out.values() for x in v[2]], sum(v[3] for v in out.values()), wall)


def summary(clients: int, lat: list[float], server_ms: list[float], inf_ms: list[float], errors: int,
            wall: float) -> dict:
    return {"clients": clients, "n": len(lat), "p50": percentile(lat, 50), "p99": percentile(lat, 99),
            "rps": len(lat) / wall, "server_p50": percentile(server_ms, 50), "inference_p50": percentile(inf_ms, 50),
            "errors": errors, "raw": (lat, server_ms, inf_ms, wall)}


def merged(runs: list[dict]) -> dict:
    """One client's rounds as one run."""
    lat, server_ms, inf_ms = ([x for r in runs for x in r["raw"][k]] for k in range(3))
    return summary(runs[0]["clients"], lat, server_ms, inf_ms, sum(r["errors"] for r in runs),
                   sum(r["raw"][3] for r in runs))


class InProcess:
    """``policy.act`` in a hot loop over the same observations, with o_{t-1}, a_{t-1} carried along."""

    def __init__(self, model_dir: Path, obs: list[tuple[np.ndarray, np.ndarray]]):
        from casog.train import load_policy

        self.policy = load_policy(model_dir)
        self.xs = [np.stack([v, w]).astype(np.uint8) for v, w in obs]
        self.prev, self.prev_a, self.i = self.xs[0], None, 0
        self.lat: list[float] = []

    def run(self, n: int, record: bool = True) -> None:
        for _ in range(n):
            x = self.xs[self.i % len(self.xs)]
            t0 = time.perf_counter()
            a, _ = self.policy.act(x, self.prev, self.prev_a)
            if record:
                self.lat.append((time.perf_counter() - t0) * 1000)
            self.prev, self.prev_a, self.i = x, a, self.i + 1

    def summary(self) -> dict:
        return {"p50": percentile(self.lat, 50), "p99": percentile(self.lat, 99)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--requests", type=int, default=300, help="requests per client")
    p.add_argument("--clients", default="1,8", help="comma-separated numbers of concurrent clients")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads for inference, server and in-process (CASOG_POLICY_THREADS; 0: torch's default)")
    p.add_argument("--rounds", type=int, default=5,
                   help="alternating rounds of the one-client HTTP run and the in-process loop")
    a = p.parse_args()

    import torch

    from backend.app import startup
    from backend.runtime import Runtime
    from backend.services import registry
    from casog.demos.generate import generate_dataset

    default_threads = torch.get_num_threads()  # before training changes it
    with tempfile.TemporaryDirectory(prefix="casog-bench-policy-") as tmp:
        tmp = Path(tmp)
        generate_dataset(tmp / "demos", seed=0)
        t0 = time.perf_counter()
        run = train_model(tmp / "demos", tmp / "run")
        print(f"trained the smoke CASOG model with the full 140x140 network in {time.perf_counter() - t0:.1f} s")
        env = service_env(tmp / "data", torque_threshold="0.8", policy_threads=str(a.threads))
        server_threads = settings_for(env).policy_threads or default_threads
        rt = Runtime(settings_for(env))
        startup(rt)
        with rt.sessions() as db:
            model_id = registry.register(db, rt.blobs, rt.journal, run, name="casog", algorithm="casog",
                                         job_id=None, dataset_id=None, metrics={}, training_hours=None).id
        rt.close()
        obs = observations(tmp / "demos", 64)
        bodies = [packed_body(v, w) for v, w in obs]
        import cv2

        from casog.sim.phantom import Phantom

        frame = np.zeros((140, 140, 3), np.uint8)  # a camera-like frame: vessel grey, wire white
        frame[Phantom.default().vessel_mask] = 128
        frame[obs[10][1]] = 255
        png = cv2.imencode(".png", frame)[1].tobytes()

        with running_service(env, tmp / "server.log") as url:
            import httpx

            r = httpx.post(f"{url}/api/v1/deployments", json={"model_id": model_id,  # a smoke model: the gate
                                                              "override_reason": "bench/policy.py latency run"},
                           timeout=60)
            assert r.status_code == 201, r.text
            http_run(url, 1, 20, bodies)  # warm-up
            with httpx.Client(base_url=url) as http:
                ping = []
                for _ in range(a.requests):
                    t0 = time.perf_counter()
                    http.get("/healthz")
                    ping.append((time.perf_counter() - t0) * 1000)
            print(f"HTTP round trip of GET /healthz (the stack without the endpoint's work): "
                  f"p50 {percentile(ping, 50):.2f} ms, p99 {percentile(ping, 99):.2f} ms")
            print(f"\nact endpoint over HTTP ({url}, SQLite, uvicorn), {a.requests} requests per client:")
            print(f"{'body':<14}{'clients':>8}{'p50 ms':>9}{'p99 ms':>9}{'req/s':>9}{'server p50':>12}"
                  f"{'infer p50':>11}{'errors':>8}")
            torch.set_num_threads(server_threads)  # as the server infers (CASOG_POLICY_THREADS)
            local = InProcess(run, obs)
            local.run(10, record=False)  # warm-up
            results = []
            for c in [int(x) for x in a.clients.split(",")]:
                if c != 1:
                    results.append(("packed masks", http_run(url, c, a.requests, bodies)))
                    continue
                rounds, share = [], [a.requests // a.rounds + (k < a.requests % a.rounds) for k in range(a.rounds)]
                for n in share:  # the same machine state for both (see the module's docstring)
                    rounds.append(http_run(url, 1, n, bodies))
                    local.run(n)
                results.append(("packed masks", merged(rounds)))
            results.append(("PNG frame", http_run(url, 1, a.requests, png=png)))
            for body, res in results:
                print(f"{body:<14}{res['clients']:>8}{res['p50']:>9.2f}{res['p99']:>9.2f}{res['rps']:>9.1f}"
                      f"{res['server_p50']:>12.2f}{res['inference_p50']:>11.2f}{res['errors']:>8}")

        if not local.lat:
            local.run(a.requests)
        loc = local.summary()
        print(f"\nin-process policy.act, same network: p50 {loc['p50']:.2f} ms, p99 {loc['p99']:.2f} ms "
              f"(torch threads {torch.get_num_threads()})")
        one = next((r for body, r in results if body == "packed masks" and r["clients"] == 1), None)
        if one is not None:
            print(f"HTTP / in-process, one client: p50 {one['p50'] / loc['p50']:.2f}x, p99 {one['p99'] / loc['p99']:.2f}x"
                  f"   (targets: p99 <= 25 ms with one client; <= 2x)")
            print(f"overhead of the endpoint, one client: HTTP p50 - server inference p50 = "
                  f"{one['p50'] - one['inference_p50']:.2f} ms; server_ms p50 - inference p50 = "
                  f"{one['server_p50'] - one['inference_p50']:.2f} ms")


if __name__ == "__main__":
    main()
