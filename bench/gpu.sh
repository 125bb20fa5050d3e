#!/usr/bin/env bash
# One GPU, at most 8 minutes: the training figures on the GPU, then one full paper-preset CASOG run.
#
#   bash bench/gpu.sh            # from the repository root, with .venv set up (README)
#
# 1. bench/train.py --device cuda: every method's steps/s at the cpu preset, CASOG's steps/s and FLOP/s
#    at the paper preset (140×140, batch 128) against a bf16 matmul on the same GPU;
# 2. one full paper-preset CASOG run (40k imitation + 50k offline RL steps, bf16, compiled update),
#    its wall time and the paper's evaluation (50 deliveries, seed 0) of the model;
# 3. --jobs: two short paper-shape CASOG runs one after the other, then at once in two processes
#    (casog reproduce --jobs 2), wall times printed.
# Each step has a timeout so the whole script stays within 8 minutes; a step cut short says so.
set -uo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${OUT:-runs/gpu-bench}
CASOG=("$PY" -c 'from casog.cli import app; app()')
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
[ -d data/demos ] || "${CASOG[@]}" dataset generate --out data/demos --seed 0 >/dev/null

echo "## 1. bench/train.py on the GPU"
timeout 75 "$PY" bench/train.py --device cuda --steps 50 --skip-d3rlpy || echo "(cut short: rc $?)"

echo "## 2. one full paper-preset CASOG run"
start=$(date +%s)
timeout 270 "${CASOG[@]}" train --algo casog --data data/demos --preset paper --seed 0 --out "$OUT/casog-paper" \
  --device cuda --set compile=true --set checkpoint_every=10000 || echo "(cut short: rc $?; resumable with --resume)"
echo "training wall time: $(( $(date +%s) - start )) s"
[ -f "$OUT/casog-paper/checkpoint/state.json" ] && cat "$OUT/casog-paper/checkpoint/state.json" | head -c 200 && echo
timeout 45 "${CASOG[@]}" eval "$OUT/casog-paper" --n 50 --seeds 0 --device cuda || echo "(evaluation cut short)"

echo "## 3. two runs one after the other vs at once (--jobs 2), 1k + 1k paper-shape steps each"
for jobs in 1 2; do
  rm -rf "$OUT/jobs$jobs"
  start=$(date +%s)
  timeout 45 "${CASOG[@]}" reproduce --preset paper --data data/demos --out "$OUT/jobs$jobs" --seeds 0,1 \
    --set pretrain_steps=1000 --set rl_steps=1000 \
    --methods casog --n 5 --no-figures --device cuda --jobs "$jobs" >/dev/null 2>&1 \
    || echo "(jobs $jobs cut short: rc $?)"
  echo "jobs $jobs: $(( $(date +%s) - start )) s for 2 runs"
done

