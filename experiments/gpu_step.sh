#!/usr/bin/env bash
# The train step's levers and the start-up on one GPU in one call (about 9 minutes on an H100):
#   1. experiments/bench_step.py at batch 256: the per-leaf optimizer, the flat one, the flat
#      one with scanned layers (compile, rate, kernel profile, losses);
#   2. the faster flat variant at batches 512 and 1024;
#   3. that variant at batch 256 with XLA's autotuning off (XLA_FLAGS), for its compile time;
#   4. experiments/bench_startup.py with that variant at batch 256 (empty cache, then warm).
#
#   source scripts/device_env.sh && OUT=/tmp/out bash experiments/gpu_step.sh
#
# Variables: OUT, CONFIG (default configs/sim_grasp.py), T1..T4 (each stage's time limit in
# seconds). Every stage writes its JSON and log under OUT as it goes.
set -uo pipefail
: "${OUT:?set OUT}"
cd "$(dirname "$0")/.."
mkdir -p "$OUT"
CFG=${CONFIG:-configs/sim_grasp.py}
HOST=--config.train.init_on_host=True
s=$SECONDS
nvidia-smi -L > "$OUT/device.txt" 2>&1
git rev-parse HEAD > "$OUT/commit.txt" 2>/dev/null
git status --short >> "$OUT/commit.txt" 2>/dev/null
stage() {  # name limit args...
  local name=$1 limit=$2; shift 2
  timeout "$limit" "$@" > "$OUT/$name.log" 2>&1
  echo "[gpu_step] $name: rc $? after $(( SECONDS - s )) s"
  grep "^\[bench_" "$OUT/$name.log" | tail -n 30
}
stage step_256 "${T1:-250}" python -m experiments.bench_step --config "$CFG" $HOST \
  --batches 256 --seconds 3 --profile_calls 8 --out "$OUT/bench_step_256.json"
# the faster of the two flat variants (flat when stage 1 did not get that far)
best=$(python3 -c "import json,sys; v=json.load(open(sys.argv[1]))['variants']['256']; \
print(max((n for n in ('flat', 'flat_scan') if n in v), key=lambda n: v[n]['step_per_s']))" \
  "$OUT/bench_step_256.json" 2>/dev/null || echo flat)
scan=False; [ "$best" = flat_scan ] && scan=True
echo "[gpu_step] best flat variant: $best"
stage startup "${T4:-190}" python -m experiments.bench_startup --config "$CFG" $HOST \
  --config.train.batch_size=256 --config.model.scan_layers=$scan --out "$OUT/bench_startup.json"
stage step_large "${T2:-100}" python -m experiments.bench_step --config "$CFG" $HOST \
  --variants "$best" --batches 512,1024 --profile_calls 5 --out "$OUT/bench_step_large.json"
XLA_FLAGS="${XLA_FLAGS:+$XLA_FLAGS }--xla_gpu_autotune_level=0" stage step_noautotune "${T3:-50}" \
  python -m experiments.bench_step --config "$CFG" $HOST --variants "$best" --batches 256 \
  --profile_calls 0 --out "$OUT/bench_step_noautotune.json"
