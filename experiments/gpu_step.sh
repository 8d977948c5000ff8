#!/usr/bin/env bash
# The start-up, the train step's levers and the paper config's speed on one GPU, in two calls
# of under 10 minutes each (STAGES picks them; XLA's GEMM autotuning off in A-C,
# --xla_gpu_autotune_level=0; on an H100 at 7c931c9 that made the step 5x slower):
#   A. experiments/bench_startup.py at batch 256: python -m posa_jax.train to its first step,
#      empty cache, then warm;
#   B. experiments/bench_train.py at the same settings, its step from A's cache: the device
#      step, the loops, where the loop's shortfall goes, DISPATCH steps per dispatch;
#   C. experiments/bench_step.py, the flat optimizer (config.optim.flat) at batches 256, 512
#      and 1024: compile, rate, kernels by class;
#   D. bench_step, flat, at batch 512 with the autotuning on (XLA's default): compile, rate,
#      kernels by class;
#   F. the same with XLA's Triton GEMMs off (--xla_gpu_enable_triton_gemm=false: cuBLAS);
#   E. experiments/bench_policy.py, the paper config: the policy call at batch 1 and the train
#      step at batch 64.
#
#   source scripts/device_env.sh && OUT=/tmp/out bash experiments/gpu_step.sh          # A B C
#   source scripts/device_env.sh && OUT=/tmp/out STAGES="D F E" bash experiments/gpu_step.sh
#
# Variables: OUT, STAGES (default "A B C"), CONFIG (default configs/sim_grasp.py), TA..TF
# (each stage's time limit in seconds), DISPATCH (default 8). Every stage writes its JSON and
# log under OUT as it goes.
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
want() { [[ " ${STAGES:-A B C} " == *" $1 "* ]]; }
want A && XLA_FLAGS=$NOTUNE stage A_startup_noautotune "${TA:-200}" \
  python -m experiments.bench_startup --config "$CFG" $ARGS --cache "$CACHE" \
  --out "$OUT/bench_startup_noautotune.json"
want B && XLA_FLAGS=$NOTUNE JAX_COMPILATION_CACHE_DIR=$CACHE stage B_train_noautotune \
  "${TB:-200}" python -m experiments.bench_train --config "$CFG" $ARGS \
  --dispatch="${DISPATCH:-8}" --seconds 4 --out "$OUT/bench_train_noautotune.json"
want C && XLA_FLAGS=$NOTUNE stage C_step_batches_noautotune "${TC:-240}" \
  python -m experiments.bench_step --config "$CFG" $ARGS --variants flat \
  --batches 256,512,1024 --seconds 3 --profile_calls 4 \
  --out "$OUT/bench_step_batches_noautotune.json"
want D && stage D_step_512_autotune "${TD:-200}" python -m experiments.bench_step \
  --config "$CFG" $ARGS --variants flat --batches 512 --seconds 3 --profile_calls 4 \
  --out "$OUT/bench_step_512_autotune.json"
want F && XLA_FLAGS="${XLA_FLAGS:+$XLA_FLAGS }--xla_gpu_enable_triton_gemm=false" \
  stage F_step_512_cublas "${TF:-150}" python -m experiments.bench_step --config "$CFG" \
  $ARGS --variants flat --batches 512 --seconds 3 --profile_calls 4 \
  --out "$OUT/bench_step_512_cublas.json"
want E && stage E_policy_paper "${TE:-200}" python -m experiments.bench_policy \
  --only call1,train --train-batches 64 --out "$OUT/bench_policy.json"
true
