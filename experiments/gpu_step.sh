#!/usr/bin/env bash
# The start-up and the train step's levers on one GPU in one call (about 9 minutes on an H100):
#   A. experiments/bench_startup.py at batch 256 with XLA's GEMM autotuning off
#      (--xla_gpu_autotune_level=0): python -m posa_jax.train to its first step, empty cache,
#      then warm;
#   B. experiments/bench_train.py at the same settings, its step from A's cache: the device
#      step, the loops, where the loop's shortfall goes, DISPATCH steps per dispatch;
#   C. experiments/bench_step.py, the flat optimizer (config.optim.flat), autotuning off, at
#      batches 256 and 512 (its step against B's per-leaf one on the same card);
#   D. bench_step (flat) at batch 256 with the autotuning on: its compile, rate and kernels.
#
#   source scripts/device_env.sh && OUT=/tmp/out bash experiments/gpu_step.sh
#
# Variables: OUT, CONFIG (default configs/sim_grasp.py), TA..TD (each stage's time limit in
# seconds), DISPATCH (default 8). Every stage writes its JSON and log under OUT as it goes.
set -uo pipefail
: "${OUT:?set OUT}"
cd "$(dirname "$0")/.."
mkdir -p "$OUT"
CFG=${CONFIG:-configs/sim_grasp.py}
ARGS="--config.train.init_on_host=True --config.train.batch_size=256"
NOTUNE="${XLA_FLAGS:+$XLA_FLAGS }--xla_gpu_autotune_level=0"
CACHE=$(mktemp -d /tmp/gpu_step_cache_XXXX)
s=$SECONDS
nvidia-smi -L > "$OUT/device.txt" 2>&1
git rev-parse HEAD > "$OUT/commit.txt" 2>/dev/null
git status --short >> "$OUT/commit.txt" 2>/dev/null
stage() {  # name limit command...
  local name=$1 limit=$2; shift 2
  timeout "$limit" "$@" > "$OUT/$name.log" 2>&1
  echo "[gpu_step] $name: rc $? at $(( SECONDS - s )) s"
  grep "^\[bench_" "$OUT/$name.log" | tail -n 30
}
XLA_FLAGS=$NOTUNE stage A_startup_noautotune "${TA:-150}" python -m experiments.bench_startup \
  --config "$CFG" $ARGS --cache "$CACHE" --out "$OUT/bench_startup_noautotune.json"
XLA_FLAGS=$NOTUNE JAX_COMPILATION_CACHE_DIR=$CACHE stage B_train_noautotune "${TB:-150}" \
  python -m experiments.bench_train --config "$CFG" $ARGS --dispatch="${DISPATCH:-8}" \
  --seconds 5 --out "$OUT/bench_train_noautotune.json"
XLA_FLAGS=$NOTUNE stage C_step_large_noautotune "${TC:-90}" python -m experiments.bench_step \
  --config "$CFG" $ARGS --variants flat --batches 256,512 --seconds 3 --profile_calls 0 \
  --out "$OUT/bench_step_large_noautotune.json"
stage D_step_autotune "${TD:-170}" python -m experiments.bench_step --config "$CFG" $ARGS \
  --variants flat --seconds 4 --profile_calls 8 --out "$OUT/bench_step_autotune.json"
