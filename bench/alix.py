"""A-LIX's shift alone: the fused CPU kernel against the reference, forward + backward per feature map.

    .venv/bin/python bench/alix.py [--batch 256] [--threads 2]

The maps are those of the paper's 140×140 input after each conv layer (channels_last, as the bf16 path
runs them, and NCHW, as float32 does); batch 256 is one offline-RL update's o_t and o_{t+1}. Prints
milliseconds (best of 5) and a clone of the map for scale (a memory-bound lower bound); asserts nothing.
"""

from __future__ import annotations

import argparse
import time

import torch

from casog.kernels import alix_shift_kernel
from casog.nets import shift_bilinear, shift_separable

MAPS = ((16, 69), (32, 34), (32, 32), (32, 30))  # (C, H = W) after each conv layer at 140×140


def best_ms(f, repeats: int = 5) -> float:
    f()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - t0)
    return best * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if alix_shift_kernel() is None:
        raise SystemExit("the fused kernel is not available (CASOG_ALIX_KERNEL=torch, or no C++ compiler)")
    shift = torch.tensor([-1.3, 0.7])
    print(f"# bench/alix.py — batch {args.batch}, {torch.get_num_threads()} threads, torch {torch.__version__}")
    print("dtype     layout        map          reference   kernel   speed-up   clone")
    for dtype in (torch.float32, torch.bfloat16):
        for channels_last in (True, False):
            fmt = torch.channels_last if channels_last else torch.contiguous_format
            for c, h in MAPS:
                z = torch.randn(args.batch, c, h, h).to(dtype).contiguous(memory_format=fmt).requires_grad_()
                g = torch.randn_like(z)
                ref = best_ms(lambda: torch.autograd.grad(shift_separable(z, shift), z, g))  # noqa: B023
                ker = best_ms(lambda: torch.autograd.grad(shift_bilinear(z, shift), z, g))  # noqa: B023
                clone = best_ms(lambda: z.detach().clone())  # noqa: B023
                layout = "channels_last" if channels_last else "NCHW"
                print(f"{str(dtype)[6:]:9s} {layout:13s} {c:2d}×{h:2d}×{h:2d}   {ref:8.1f}   {ker:7.1f}   "
                      f"{ref / ker:6.2f}×   {clone:6.1f}")


if __name__ == "__main__":
    main()
