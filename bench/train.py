"""Training throughput: prints figures, asserts nothing.

    .venv/bin/python bench/train.py [--data data/demos] [--steps 20] [--skip-d3rlpy]

1. CASOG update steps/s (sampling + unpacking + one full update) at the ``cpu`` and ``paper`` presets,
   both loops, and the time of one TD pass over the dataset;
2. our discrete CQL vs d3rlpy's ``DiscreteCQL`` on the same conv encoder + 2×256 MLP, the same twin
   critics and batch (d3rlpy: ``pip install --no-deps d3rlpy`` and its light dependencies; it is not a
   project dependency). d3rlpy samples host-side numpy observations stored unpacked at the network's
   input size; ours samples on the device from the bit-packed frames;
3. FLOP/s of our CASOG step (``torch.utils.flop_counter``) beside a large matmul's.

Without a dataset folder a synthetic one (``casog.train.toy``) of the paper's size is used.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from casog.train import make_config  # noqa: E402
from casog.train.data import DeviceData  # noqa: E402
from casog.train.per import TransitionSampler  # noqa: E402
from casog.train.toy import toy_transitions  # noqa: E402
from casog.train.trainer import build_algorithm, load_transitions, mean_abs_td, resolve_device  # noqa: E402


def timed_steps(cfg, t, device, steps: int, phase: str, warmup: int = 3) -> float:
    """steps/s of the trainer's inner loop (sample, unpack, update, transition-weight update)."""
    torch.manual_seed(0)
    algo = build_algorithm(cfg, device)
    data = DeviceData(t, device, algo.net.prepare)
    sampler = TransitionSampler(len(data), device, prioritised=cfg.per and algo.uses_transition_weights)

    def run(n):
        for _ in range(n):
            idx = sampler.sample(cfg.batch_size)
            _, td = algo.update(data.batch(idx), phase)
            if td is not None:
                sampler.update(idx, td)
        if device.type == "cuda":
            torch.cuda.synchronize()

    run(warmup)
    best = 0.0
    for _ in range(2):  # best of two: this machine is shared
        t0 = time.perf_counter()
        run(steps)
        best = max(best, steps / (time.perf_counter() - t0))
    return best


def casog_rates(t, device, steps: int) -> None:
    print("\n## CASOG update steps/s (best of 2)")
    for preset, n in (("cpu", steps), ("paper", max(3, steps // 5))):
        cfg = make_config("casog", preset, device=str(device))
        rates = {ph: timed_steps(cfg, t, device, n, ph) for ph in ("pretrain", "rl")}
        algo = build_algorithm(cfg, device)
        data = DeviceData(t, device, algo.net.prepare)
        t0 = time.perf_counter()
        mean_abs_td(algo, data, cfg.eval_batch)
        td_s = time.perf_counter() - t0
        total = cfg.pretrain_steps / rates["pretrain"] + cfg.rl_steps / rates["rl"]
        print(f"{preset:6s} batch {cfg.batch_size:3d} input {cfg.net.input_shape}: pretrain {rates['pretrain']:.2f}/s, "
              f"rl {rates['rl']:.2f}/s; TD pass over {len(t)} transitions {td_s:.1f} s; "
              f"{cfg.total_steps} steps ≈ {total / 60:.1f} min + evaluations")


def cql_vs_d3rlpy(t, device, steps: int) -> None:
    print("\n## discrete CQL: ours vs d3rlpy (same encoder, twin critics, batch, input)")
    cfg = make_config("cql", "cpu", pretrain_steps=0, rl_steps=10, device=str(device))
    ours = timed_steps(cfg, t, device, steps, "rl")
    try:
        import d3rlpy  # noqa: F401
        from d3rlpy.algos import DiscreteCQLConfig
        from d3rlpy.dataset import MDPDataset
        from d3rlpy.models.encoders import EncoderFactory
    except Exception as e:  # noqa: BLE001 - any import failure means "not available"
        print(f"ours {ours:.2f} steps/s; d3rlpy not importable ({type(e).__name__}: {e})")
        return
    from torch import nn

    from casog.nets import Encoder, EnsembleMLP

    # The network input d3rlpy sees: our 4 channels, already max-pooled to the cpu preset's size.
    net_cfg = dataclasses.replace(cfg.net, image_shape=cfg.net.input_shape, downsample=1)
    probe = DeviceData(t, torch.device("cpu"), lambda x: torch.nn.functional.max_pool2d(x.float(), cfg.net.downsample))
    obs = torch.cat([probe.batch(torch.arange(i, min(i + 256, len(t)))).x for i in range(0, len(t), 256)])
    obs = obs.to(torch.uint8).numpy()  # (N, 4, H', W')

    class _Enc(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = Encoder(net_cfg)
            c, h, w = net_cfg.conv_out_shape
            self.mlp = EnsembleMLP(c * h * w, net_cfg.hidden, net_cfg.hidden_layers - 1, net_cfg.hidden, 1)

        def forward(self, x):
            return torch.relu(self.mlp(self.conv(x.float()))[0])  # (B, 256); d3rlpy adds the last linear

    @dataclasses.dataclass()
    class CasogEncoderFactory(EncoderFactory):
        def create(self, observation_shape):
            return _Enc()

        @staticmethod
        def get_type() -> str:
            return "casog_bench"

    timeouts = np.zeros(len(t), dtype=bool)
    ends = np.r_[t.episode[1:] != t.episode[:-1], True]
    timeouts[ends & ~t.done] = True
    ds = MDPDataset(obs, t.action.astype(np.int64), t.reward.astype(np.float32), t.done.astype(np.float32),
                    timeouts.astype(np.float32))
    algo = DiscreteCQLConfig(batch_size=cfg.batch_size, learning_rate=cfg.lr_critic, gamma=cfg.gamma,
                             n_critics=2, alpha=cfg.cql_alpha, encoder_factory=CasogEncoderFactory()
                             ).create(device="cuda:0" if device.type == "cuda" else "cpu:0")
    algo.build_with_dataset(ds)

    def run(n):
        for _ in range(n):
            algo.update(ds.sample_transition_batch(cfg.batch_size))

    run(3)
    theirs = 0.0
    for _ in range(2):
        t0 = time.perf_counter()
        run(steps)
        theirs = max(theirs, steps / (time.perf_counter() - t0))
    print(f"ours {ours:.2f} steps/s, d3rlpy {theirs:.2f} steps/s: ratio {ours / theirs:.2f}× "
          f"(batch {cfg.batch_size}, input {net_cfg.image_shape}, bf16 convs in both)")


def flops(t, device, steps: int) -> None:
    from torch.utils.flop_counter import FlopCounterMode

    print("\n## FLOP/s")
    cfg = make_config("casog", "cpu", device=str(device))
    algo = build_algorithm(cfg, device)
    data = DeviceData(t, device, algo.net.prepare)
    b = data.batch(torch.randint(len(data), (cfg.batch_size,), device=device))
    with FlopCounterMode(display=False) as fc:
        algo.update(b, "rl")
    per_step = fc.get_total_flops()
    rate = timed_steps(cfg, t, device, steps, "rl")
    print(f"CASOG rl step (cpu preset): {per_step / 1e9:.2f} GFLOP/step × {rate:.2f} steps/s = "
          f"{per_step * rate / 1e9:.1f} GFLOP/s")
    n = 2048 if device.type == "cpu" else 8192
    for dt in (torch.float32, torch.bfloat16):
        a = torch.randn(n, n, device=device, dtype=dt)
        a @ a
        t0 = time.perf_counter()
        reps = 5
        for _ in range(reps):
            a @ a
        if device.type == "cuda":
            torch.cuda.synchronize()
        print(f"{n}×{n} {str(dt)[6:]} matmul: {2 * n**3 * reps / (time.perf_counter() - t0) / 1e9:.1f} GFLOP/s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="data/demos", help="dataset folder (synthetic data when absent)")
    ap.add_argument("--steps", type=int, default=20, help="timed steps per measurement")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--skip-d3rlpy", action="store_true")
    args = ap.parse_args()
    device = resolve_device(args.device)
    if device.type == "cpu":
        torch.set_num_threads(args.threads)
    if Path(args.data).is_dir():
        t = load_transitions(args.data)
        src = args.data
    else:
        t = toy_transitions(n_episodes=42, steps=60)
        src = "synthetic (casog.train.toy)"
    print(f"# bench/train.py — {len(t)} transitions from {src}; device {device}, "
          f"{torch.get_num_threads()} threads, torch {torch.__version__}")
    casog_rates(t, device, args.steps)
    if not args.skip_d3rlpy:
        cql_vs_d3rlpy(t, device, args.steps)
    flops(t, device, args.steps)


if __name__ == "__main__":
    main()
