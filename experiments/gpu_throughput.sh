#!/usr/bin/env bash
# The training-throughput numbers of one config in one call (about 10 minutes on an H100):
#   1. experiments/bench_startup.py: python -m posa_jax.train to its first step, from an empty
#      compile cache (as on a fresh machine), then again with that cache warm;
#   2. experiments/bench_train.py at the same settings: device step alone, host loader, the
#      host and device-resident loops and DISPATCH steps per dispatch, its compiles loaded
#      from that cache.
#
#   source scripts/device_env.sh && OUT=/tmp/out bash experiments/gpu_throughput.sh
#
# Variables: OUT (results: bench_startup.json, bench_train.json, their logs), CONFIG (default
# configs/sim_grasp.py), ARGS (--config.* for both, default batch 256 with the init on the
# host), DISPATCH (default 8), T_STARTUP and T_TRAIN (time limits in seconds, default 300 and
# 300), SECONDS_PER (seconds per measured phase of bench_train, default 6). If a start-up run
# fails, bench_train still runs, without the init on the host. On an H100 (9df6ca4) the cold
# start-up run alone took 165 s at batch 256 (experiments/results/gpu/throughput_h100_9df6ca4/).
set -uo pipefail
: "${OUT:?set OUT}"
cd "$(dirname "$0")/.."
mkdir -p "$OUT"
CFG=${CONFIG:-configs/sim_grasp.py}
ARGS=${ARGS:---config.train.batch_size=256 --config.train.init_on_host=True}
CACHE=$(mktemp -d /tmp/throughput_cache_XXXX)
s=$SECONDS
nvidia-smi -L > "$OUT/device.txt" 2>&1
git rev-parse HEAD > "$OUT/commit.txt" 2>/dev/null
git status --short >> "$OUT/commit.txt" 2>/dev/null
timeout "${T_STARTUP:-300}" python -m experiments.bench_startup --config "$CFG" $ARGS \
  --cache "$CACHE" --out "$OUT/bench_startup.json" > "$OUT/bench_startup.log" 2>&1
rc=$?
echo "[throughput] bench_startup: rc $rc after $(( SECONDS - s )) s"
grep "^\[bench_startup\]" "$OUT/bench_startup.log"
# a run that failed (not one cut by the limit) drops the host init for bench_train
failed=$(python3 -c "import json,sys; r=json.load(open(sys.argv[1]))['runs']; \
print(int(any(x['returncode'] for x in r)))" "$OUT/bench_startup.json" 2>/dev/null || echo 1)
[ "$rc" = 0 ] || tail -n 20 "$OUT/bench_startup.log"
[ "$failed" = 0 ] || ARGS=${ARGS//--config.train.init_on_host=True/}
JAX_COMPILATION_CACHE_DIR=$CACHE timeout "${T_TRAIN:-300}" python -m experiments.bench_train \
  --config "$CFG" $ARGS --dispatch="${DISPATCH:-8}" --seconds "${SECONDS_PER:-6}" \
  --out "$OUT/bench_train.json" > "$OUT/bench_train.log" 2>&1
echo "[throughput] bench_train: rc $? after $(( SECONDS - s )) s"
grep "^\[bench_train" "$OUT/bench_train.log" | tail -n 20
