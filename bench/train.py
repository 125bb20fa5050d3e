"""Training throughput: prints figures, asserts nothing.

    .venv/bin/python bench/train.py [--data data/demos] [--steps 30] [--device auto] [--baseline REF] [--only-preset]

Everything issue #9's part B asks for, in one run and one process (so the ratios compare like with like
on a shared machine):

1. update steps/s (sampling + unpacking + one full update, best of 3) of every method at the ``cpu``
   preset, every phase (imitation, the critic's pretraining steps after it, offline RL), with the
   minutes one run of the preset takes at those rates (CASOG and CQL also with the previous preset's
   ``pretrain_critic="joint"``: J(Q) at every imitation step); CASOG at the
   ``paper`` preset; (1b) CASOG with A-LIX on at the ``cpu`` preset, eager and compiled, with the
   fused kernel and with the reference shift;
2. FLOP/s of one CASOG offline-RL update at the paper's shape (140×140, batch 128), counted by
   ``torch.utils.flop_counter`` (convolutions and matmuls: the model's FLOPs; A-LIX's gathers count
   none), as a fraction of a bf16 matmul's FLOP/s timed in the same process; and the median of that
   ratio over rounds that time the update and the matmul in turn (this VM's matmul throughput swings
   2× within minutes, so a ratio of two best-ofs taken minutes apart moves with it);
3. our discrete CQL against d3rlpy's ``DiscreteCQL`` with the same conv encoder + 2×256 MLP, twin
   critics, batch and input, alternated in the same process (d3rlpy: ``pip install --no-deps d3rlpy``
   plus gym, h5py, structlog, colorama, dataclasses-json, scikit-learn; not a project dependency);
4. ``--baseline REF``: the same cpu-preset CASOG figures of the commit REF (its own bench/train.py
   in a temporary ``git worktree``), run in this invocation, and the speed-up over it.

Without a dataset folder a synthetic one (``casog.train.toy``) of the paper's size is used.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from casog.kernels import ENV as ALIX_ENV  # noqa: E402
from casog.kernels import alix_shift_kernel  # noqa: E402
from casog.train import make_config  # noqa: E402
from casog.train.data import DeviceData  # noqa: E402
from casog.train.per import TransitionSampler  # noqa: E402
from casog.train.runtime import fast_bf16, keep_freed_memory, resolve_device, resolve_precision  # noqa: E402
from casog.train.toy import toy_transitions  # noqa: E402
from casog.train.trainer import build_algorithm, load_transitions, mean_abs_td, rl_data  # noqa: E402

REPEATS = 3  # best of: this machine is shared
PAIRED_ROUNDS = 5  # section 2: update and matmul timed in turn, the ratio's median


def config(algo: str, preset: str, device: torch.device, **kw):
    return resolve_precision(make_config(algo, preset, {"device": str(device), **kw}), device)


def stepper(cfg, t, device, phase: str):
    """A closure running n trainer steps (sample, unpack, update, transition-weight update)."""
    torch.manual_seed(0)
    algo = build_algorithm(cfg, device)
    algo.train_mode()
    data = DeviceData(t, device, algo.net.cfg)
    if phase != "pretrain":  # as the trainer: a frozen encoder's cached features where the config has them
        data = rl_data(algo, data, cfg.eval_batch)
    sampler = TransitionSampler(len(data), device, prioritised=cfg.per and algo.uses_transition_weights)

    def run(n: int) -> None:
        for _ in range(n):
            idx = sampler.sample(cfg.batch_size)
            _, td = algo.update(data.batch(idx), phase)
            if td is not None:
                sampler.update(idx, td)
        if device.type == "cuda":
            torch.cuda.synchronize()

    return algo, data, run


def rate(run, steps: int, warmup: int = 3) -> float:
    run(warmup)
    best = 0.0
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        run(steps)
        best = max(best, steps / (time.perf_counter() - t0))
    return best


def preset_rates(t, device, steps: int) -> dict[str, float]:
    print("\n## 1. Update steps/s at the cpu preset (best of 3), and one run's training time")
    out = {}
    # The preset runs pretraining's J(Q) steps after imitation (pretrain_critic="after"); "joint" is the
    # previous preset (Algorithm 1's order), timed beside it.
    joint = {"pretrain_critic": "joint"}
    for algo_name, kw in (("casog", {}), ("casog", joint), ("casog-no-alix", {}), ("bc", {}), ("bcq", {}),
                          ("cql", {}), ("cql", joint)):
        cfg = config(algo_name, "cpu", device, **kw)
        phases = [ph for ph, n in (("pretrain", cfg.pretrain_steps), ("critic", cfg.critic_steps),
                                   ("rl", cfg.rl_steps)) if n]
        r = {ph: rate(stepper(cfg, t, device, ph)[2], steps) for ph in phases}
        minutes = (cfg.pretrain_steps / r.get("pretrain", 1) + cfg.critic_steps / r.get("critic", 1)
                   + cfg.rl_steps / r.get("rl", 1)) / 60
        name = algo_name + (" (joint)" if kw else "")
        out.update({f"{name}/{ph}": v for ph, v in r.items()})
        out[f"{name}/minutes"] = minutes
        steps_text = " + ".join(str(n) for n in (cfg.pretrain_steps, cfg.critic_steps, cfg.rl_steps) if n) \
            if cfg.critic_steps else f"{cfg.pretrain_steps} + {cfg.rl_steps}"
        cached = ""
        if kw:
            cached = (f" (pretrain_critic=joint, the previous preset: the preset's run, critic after "
                      f"imitation, is {minutes / out[f'{algo_name}/minutes']:.2f}× faster)")
        if "rl" in r and not kw and build_algorithm(cfg, device).caches_rl_features:
            per_step = rate(stepper(dataclasses.replace(cfg, rl_feature_cache=False), t, device, "rl")[2], steps)
            out[f"{algo_name}/rl-per-step-encoder"] = per_step
            cached = f" (cached features; {per_step:.2f}/s with the encoder per step: {r['rl'] / per_step:.1f}×)"
        print(f"{name:14s} " + ", ".join(f"{ph} {v:6.2f}/s" for ph, v in r.items())
              + f"   {steps_text} steps ≈ {minutes:5.1f} min + evaluations" + cached)
    cfg = config("casog", "cpu", device)
    algo, data, _ = stepper(cfg, t, device, "rl")
    t0 = time.perf_counter()
    mean_abs_td(algo, data, cfg.eval_batch)
    print(f"one TD evaluation over {len(t)} transitions: {time.perf_counter() - t0:.1f} s "
          f"(every {cfg.eval_every} steps); batch {cfg.batch_size}, input {cfg.net.input_shape}, "
          f"bf16 {cfg.net.bf16}, channels_last {cfg.net.channels_last}")
    return out


def matmul_flops(device, dtype, n: int) -> float:
    a = torch.randn(n, n, device=device, dtype=dtype)
    a @ a
    best = 0.0
    for _ in range(REPEATS):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        for _ in range(5):
            a @ a
        if device.type == "cuda":
            torch.cuda.synchronize()
        best = max(best, 2 * n**3 * 5 / (time.perf_counter() - t0))
    return best


def paired_ratio(run, flop_per_step: float, steps: int, device, dtype, sizes) -> tuple[float, float, float, str]:
    """The update's FLOP/s over the matmul's, measured in alternation ``PAIRED_ROUNDS`` times (this VM's
    matmul throughput was seen to swing 2× within minutes): median, min and max of the rounds' ratios,
    and the matmul's range."""
    ratios, mms = [], []
    for _ in range(PAIRED_ROUNDS):
        r = rate(run, steps, warmup=1)
        mm = max(matmul_flops(device, dtype, s) for s in sizes)
        ratios.append(flop_per_step * r / mm)
        mms.append(mm)
    ratios.sort()
    return ratios[len(ratios) // 2], ratios[0], ratios[-1], f"{min(mms) / 1e9:.0f}–{max(mms) / 1e9:.0f} GFLOP/s"


def paper_shape(t, device, steps: int) -> None:
    from torch.utils.flop_counter import FlopCounterMode

    print("\n## 2. One CASOG offline-RL update at the paper's shape vs a bf16 matmul, same process")
    cfg = config("casog", "paper", device)
    algo, data, run = stepper(cfg, t, device, "rl")
    b = data.batch(torch.randint(len(data), (cfg.batch_size,), device=device))
    with FlopCounterMode(display=False) as fc:
        algo.update(b, "rl")
    per_step = fc.get_total_flops()
    n_steps = max(3, steps // 3) if device.type == "cpu" else steps
    r_rl = rate(run, n_steps, warmup=2)
    r_pre = rate(stepper(cfg, t, device, "pretrain")[2], n_steps, warmup=2)
    sizes = (2048, 4096) if device.type == "cpu" else (8192,)
    # Without a bf16 matrix unit (no AMX) a bf16 matmul is emulated, tens of times slower: one small size.
    mm16 = max(matmul_flops(device, torch.bfloat16, s) for s in (sizes if fast_bf16(device) else (1024,)))
    mm32 = max(matmul_flops(device, torch.float32, s) for s in sizes)
    ours = per_step * r_rl
    print(f"paper preset (140×140, batch {cfg.batch_size}, bf16 {cfg.net.bf16}): pretrain {r_pre:.2f}/s, rl {r_rl:.2f}/s; "
          f"40k + 50k steps ≈ {(cfg.pretrain_steps / r_pre + cfg.rl_steps / r_rl) / 3600:.1f} h")
    print(f"CASOG rl update: {per_step / 1e9:.1f} GFLOP × {r_rl:.2f} steps/s = {ours / 1e9:.0f} GFLOP/s")
    print(f"matmul: bf16 {mm16 / 1e9:.0f} GFLOP/s, float32 {mm32 / 1e9:.0f} GFLOP/s")
    mm_dtype = torch.bfloat16 if cfg.net.bf16 else torch.float32
    med, lo, hi, mm_range = paired_ratio(run, per_step, n_steps, device, mm_dtype, sizes)
    if cfg.net.bf16:
        print(f"ratio: the update reaches {100 * ours / mm16:.1f} % of the bf16 matmul's FLOP/s")
    else:  # no bf16 matrix unit: bf16 is emulated, the update trains in float32; compare like with like
        print(f"ratio: the update (float32: no bf16 matrix unit here) reaches {100 * ours / mm32:.1f} % of the "
              "float32 matmul's FLOP/s")
    print(f"paired ({PAIRED_ROUNDS} rounds of update then matmul): median {100 * med:.1f} % "
          f"(rounds {100 * lo:.1f}–{100 * hi:.1f} %; the {str(mm_dtype)[6:]} matmul ranged {mm_range})")
    print(f"A-LIX shift: {'fused CPU kernel (casog/kernels)' if alix_fused(device) else 'reference (shift_separable)'}")
    if alix_fused(device):
        # The same update with the reference shift (CASOG_ALIX_KERNEL=torch): what the kernel gains.
        with reference_shift():
            r_ref = rate(stepper(cfg, t, device, "rl")[2], n_steps, warmup=2)
        print(f"with the reference shift instead: rl {r_ref:.2f}/s = {per_step * r_ref / 1e9:.0f} GFLOP/s "
              f"(the fused kernel: {r_rl / r_ref:.2f}×)")
    # The same update without the A-LIX layers (casog-no-alix): how much of the gap is A-LIX's
    # memory-bound shifting, which adds no FLOPs.
    cfg = config("casog-no-alix", "paper", device)
    plain = stepper(cfg, t, device, "rl")[2]
    r_plain = rate(plain, n_steps, warmup=2)
    med, lo, hi, _ = paired_ratio(plain, per_step, n_steps, device, mm_dtype, sizes)
    print(f"without A-LIX (casog-no-alix): rl {r_plain:.2f}/s = {per_step * r_plain / 1e9:.0f} GFLOP/s, "
          f"{100 * per_step * r_plain / (mm16 if cfg.net.bf16 else mm32):.1f} % of the "
          f"{'bf16' if cfg.net.bf16 else 'float32'} matmul; paired: median {100 * med:.1f} % "
          f"({100 * lo:.1f}–{100 * hi:.1f} %)")


def alix_fused(device) -> bool:
    return device.type == "cpu" and alix_shift_kernel() is not None


@contextlib.contextmanager
def reference_shift():
    """A-LIX with the reference shift (``CASOG_ALIX_KERNEL=torch``) inside the block."""
    os.environ[ALIX_ENV] = "torch"
    alix_shift_kernel.cache_clear()
    torch._dynamo.reset()  # a compiled graph holds the kernel's availability as a constant
    try:
        yield
    finally:
        del os.environ[ALIX_ENV]
        alix_shift_kernel.cache_clear()
        torch._dynamo.reset()


def alix_at_cpu_preset(t, device, steps: int) -> None:
    """CASOG with A-LIX on at the cpu preset (S scaled to the 70×70 input, as the results' A-LIX row),
    pretraining and offline RL, eager and compiled; on CPU also with the reference shift."""
    print("\n## 1b. CASOG with A-LIX at the cpu preset (S0 = 0.625 px): eager vs torch.compile")
    alix = {"net.alix": True, "net.shift_init": 0.625, "net.shift_max": 1.25}
    shifts = [("reference shift", contextlib.nullcontext)]
    if alix_fused(device):
        shifts = [("fused kernel", contextlib.nullcontext), ("reference shift", reference_shift)]
    for label, ctx in shifts:
        for compiled in (False, True):
            with ctx():
                torch._dynamo.reset()
                cfg = config("casog", "cpu", device, compile=compiled, **alix)
                r = {ph: rate(stepper(cfg, t, device, ph)[2], steps) for ph in ("pretrain", "rl")}
            print(f"{label:15s} compile={compiled!s:5s}: pretrain {r['pretrain']:6.2f}/s, rl {r['rl']:6.2f}/s")


def cql_vs_d3rlpy(t, device, steps: int) -> None:
    print("\n## 3. Discrete CQL: ours vs d3rlpy's DiscreteCQL (same encoder, twin critics, batch, input)")
    try:
        from d3rlpy.algos import DiscreteCQLConfig
        from d3rlpy.dataset import MDPDataset
        from d3rlpy.models.encoders import EncoderFactory
    except Exception as e:  # noqa: BLE001 - any import failure means "not available"
        print(f"d3rlpy not importable ({type(e).__name__}: {e}); skipped")
        return
    from torch import nn

    from casog.nets import Encoder, EnsembleMLP

    # rl_encoder="critic": d3rlpy trains its encoder, so ours does too (the cpu preset freezes it)
    cfg = config("cql", "cpu", device, pretrain_steps=0, rl_steps=10, rl_encoder="critic")
    _, _, ours_run = stepper(cfg, t, device, "rl")
    # The network input d3rlpy sees: our 4 channels, already max-pooled to the cpu preset's size.
    net_cfg = dataclasses.replace(cfg.net, image_shape=cfg.net.input_shape, downsample=1)
    probe = DeviceData(t, torch.device("cpu"), dataclasses.replace(cfg.net, bf16=False, channels_last=False))
    obs = torch.cat([probe.batch(torch.arange(i, min(i + 256, len(t)))).x for i in range(0, len(t), 256)])
    obs = obs.to(torch.uint8).numpy()  # (N, 4, H', W')

    class _Enc(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = Encoder(net_cfg)
            c, h, w = net_cfg.conv_out_shape
            self.mlp = EnsembleMLP(c * h * w, net_cfg.hidden, net_cfg.hidden_layers - 1, net_cfg.hidden, 1,
                                   bf16_hidden=net_cfg.bf16)

        def forward(self, x):
            return torch.relu(self.mlp(self.conv(x))[0])  # (B, 256); d3rlpy adds the last linear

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
    d3 = DiscreteCQLConfig(batch_size=cfg.batch_size, learning_rate=cfg.lr_critic, gamma=cfg.gamma,
                           n_critics=2, alpha=cfg.cql_alpha, encoder_factory=CasogEncoderFactory()
                           ).create(device="cuda:0" if device.type == "cuda" else "cpu:0")
    d3.build_with_dataset(ds)

    def theirs_run(n):
        for _ in range(n):
            d3.update(ds.sample_transition_batch(cfg.batch_size))

    ours_run(3)
    theirs_run(3)
    ours = theirs = 0.0
    for _ in range(REPEATS):  # alternated, so a change in the machine's load hits both
        ours = max(ours, rate(ours_run, steps, warmup=0))
        theirs = max(theirs, rate(theirs_run, steps, warmup=0))
    print(f"ours {ours:.2f} steps/s, d3rlpy {theirs:.2f} steps/s: ratio {ours / theirs:.2f}× "
          f"(batch {cfg.batch_size}, input {net_cfg.image_shape}, bf16 {net_cfg.bf16} in both)")


def baseline(ref: str, data: str, steps: int, now: dict[str, float]) -> None:
    print(f"\n## 4. Against {ref}: its own bench/train.py, cpu-preset CASOG, in this run")
    with tempfile.TemporaryDirectory() as tmp:
        wt = Path(tmp) / "baseline"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(wt), ref], check=True,
                       capture_output=True)
        try:
            out = subprocess.run([sys.executable, "-c", _BASELINE, str(wt), str(Path(data).resolve()), str(steps)],
                                 capture_output=True, text=True, check=True).stdout
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(wt)], check=False,
                           capture_output=True)
    rates = {k: float(v) for k, v in re.findall(r"(pretrain|rl) ([\d.]+)", out)}
    # A pretraining step of REF is one imitation and one J(Q) update: the preset now does the same work
    # as an imitation step plus a critic step on cached features ("after"), or as one joint step.
    after = 1 / (1 / now["casog/pretrain"] + 1 / now["casog/critic"])
    for label, new in (("pretrain (imitation + critic step, as the preset now)", after),
                       ("pretrain (joint step)", now["casog (joint)/pretrain"]), ("rl", now["casog/rl"])):
        old = rates["rl" if label == "rl" else "pretrain"]
        print(f"casog {label}: {ref} {old:.2f}/s → now {new:.2f}/s: {new / old:.2f}×")


# Runs in the baseline worktree: the old code's cpu-preset CASOG step rates, timed as above (its own
# DeviceData and config; the old preset's bf16 + channels_last flags).
_BASELINE = r"""
import sys, time, torch
sys.path.insert(0, sys.argv[1])
from casog.train import make_config
from casog.train.data import DeviceData
from casog.train.per import TransitionSampler
from casog.train.trainer import build_algorithm, load_transitions
torch.set_num_threads(2)
t = load_transitions(sys.argv[2])
steps = int(sys.argv[3])
for ph in ("pretrain", "rl"):
    cfg = make_config("casog", "cpu", device="cpu")
    torch.manual_seed(0)
    algo = build_algorithm(cfg, torch.device("cpu"))
    algo.train_mode()
    data = DeviceData(t, torch.device("cpu"), algo.net.prepare)
    s = TransitionSampler(len(data), torch.device("cpu"), prioritised=True)
    def run(n):
        for _ in range(n):
            idx = s.sample(cfg.batch_size)
            _, td = algo.update(data.batch(idx), ph)
            if td is not None:
                s.update(idx, td)
    run(3)
    best = 0.0
    for _ in range(3):
        t0 = time.perf_counter(); run(steps); best = max(best, steps / (time.perf_counter() - t0))
    print(ph, best)
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="data/demos", help="dataset folder (synthetic data when absent)")
    ap.add_argument("--steps", type=int, default=30, help="timed steps per measurement")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--skip-d3rlpy", action="store_true")
    ap.add_argument("--skip-paper", action="store_true", help="skip the paper-shape figures (section 2)")
    ap.add_argument("--only-paper", action="store_true", help="section 2 alone")
    ap.add_argument("--only-alix", action="store_true", help="section 1b alone")
    ap.add_argument("--only-preset", action="store_true", help="section 1 alone")
    ap.add_argument("--baseline", metavar="REF", help="also time the cpu preset of this commit (section 4)")
    args = ap.parse_args()
    device = resolve_device(args.device)
    if device.type == "cpu":
        torch.set_num_threads(args.threads)
        keep_freed_memory()
    if Path(args.data).is_dir():
        t = load_transitions(args.data)
        src = args.data
    else:
        t = toy_transitions(n_episodes=42, steps=60)
        src = "synthetic (casog.train.toy)"
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU"
    print(f"# bench/train.py — {len(t)} transitions from {src}; device {device} ({name}), "
          f"{torch.get_num_threads()} threads, torch {torch.__version__}")
    if args.only_paper:
        paper_shape(t, device, args.steps)
        return
    if args.only_alix:
        alix_at_cpu_preset(t, device, args.steps)
        return
    now = preset_rates(t, device, args.steps)
    if args.only_preset:
        return
    alix_at_cpu_preset(t, device, args.steps)
    if not args.skip_paper:
        paper_shape(t, device, args.steps)
    if not args.skip_d3rlpy:
        cql_vs_d3rlpy(t, device, args.steps)
    if args.baseline:
        if not Path(args.data).is_dir():
            print("\n## 4. --baseline needs a dataset folder; skipped")
        else:
            baseline(args.baseline, args.data, args.steps, now)


if __name__ == "__main__":
    main()
