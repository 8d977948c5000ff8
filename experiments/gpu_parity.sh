#!/usr/bin/env bash
# One device call: issue 30's convergence parity at GPU scale. configs/gpu_grasp.py's 600 demos
# (generated here), then experiments/batch_parity.py at batches 64 and 256 for EPOCHS epochs:
# the lr, the warm-ups and the EMA decay stated for batch 64 and kept in samples at 256, every
# export judged on the same validation windows in batches of 64.
#
#   source scripts/device_env.sh && OUT=/tmp/out bash experiments/gpu_parity.sh
#
# Variables: OUT, EPOCHS (default 6: about 400 s in all on an H100, at the 40 steps/s that
# batch 128 trains at), BATCHES (default 64,256), SEED (default 0), TP (the parity runs' time
# limit, default 450 s), CONFIG (default configs/gpu_grasp.py; configs/sim_grasp.py is the
# throughput's model: its 1,200 demos at 96 px need two calls on one warm machine, the first
# with TP=1 to make the data alone, the second to train), WORK (default runs/gpu_parity;
# runs/gpu_parity_<config> for another CONFIG), EXTRA (more --config.<key>=<value> overrides
# for every run, e.g. --config.train.init_on_host=True). A second call on the same warm
# machine keeps the data and a finished run (its training resumes at its end); a run cut by
# TP starts again, since batch_parity saves no checkpoint before a run's end. The JSON
# ($OUT/batch_parity_gpu.json) is written after every run.
set -uo pipefail
: "${OUT:?set OUT}"
cd "$(dirname "$0")/.."
CFG=${CONFIG:-configs/gpu_grasp.py}
NAME=$(basename "$CFG" .py)
W=${WORK:-runs/gpu_parity$([ "$NAME" = gpu_grasp ] || echo "_$NAME")}
mkdir -p "$W" "$OUT"
s=$SECONDS
nvidia-smi -L > "$OUT/device.txt" 2>&1
{ git rev-parse HEAD; git status --short; } > "$OUT/commit.txt" 2>/dev/null
if compgen -G "$W/data/*/*/episodes.json" > /dev/null; then   # as gpu_grasp.sh checks
  echo "[gpu_parity] data already here"
else
  python -m posa_jax.data.generate --config "$CFG" --config.data.dir="$W/data" \
    > "$OUT/generate.log" 2>&1 \
    || { echo "[gpu_parity] generate failed"; tail -n 20 "$OUT/generate.log"; exit 1; }
  echo "[gpu_parity] data at $(( SECONDS - s )) s"
fi
timeout "${TP:-450}" python -m experiments.batch_parity --config "$CFG" --data "$W/data" \
  --epochs "${EPOCHS:-6}" --batches "${BATCHES:-64,256}" --workdir "$W/runs_s${SEED:-0}" \
  --out "$OUT/batch_parity_gpu.json" --config.seed="${SEED:-0}" ${EXTRA:-} \
  > "$OUT/parity.log" 2>&1
echo "[gpu_parity] parity rc $? at $(( SECONDS - s )) s"
grep "^\[batch_parity\]" "$OUT/parity.log" | tail -n 12
cp "$W"/runs_s"${SEED:-0}"/*.log "$OUT/" 2>/dev/null
true
