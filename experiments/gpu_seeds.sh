#!/usr/bin/env bash
# Several trainings of configs/gpu_grasp.py side by side on one card (training seeds, the
# uniform-perception baseline, the number of updates), on the data that an
# experiments/gpu_grasp.sh call left on the same warm machine, then each one's evaluation. The
# rows of PosA against uniform perception and of the updates table (docs/grasp.md).
#
#   source scripts/device_env.sh && OUT=/tmp/out RUNS="posa:1 uniform:0" bash experiments/gpu_seeds.sh
#
# Variables: OUT (results: gpu_seeds.tgz, timeline.log, and the runs' exported weights in
# exports.tgz), RUNS (variant:seed words; variants below), WORK (gpu_grasp.sh's workdir,
# default runs/gpu_grasp; its data/ is read), BUDGET (seconds for the whole script, default
# 560), EVAL_RESERVE (seconds kept for the evaluations, default 120), CONDITIONS (default
# basic; empty: none), CONFIG_ARGS (--config.* for every step, as in gpu_grasp.sh). The trainings share the card: each gets 1/n of its memory. A second call goes
# on where the first stopped (each training resumes from its checkpoint; an evaluation with
# its results.json is not redone).
set -uo pipefail
: "${OUT:?set OUT}"
W=${WORK:-runs/gpu_grasp}
R=$W/results/gpu_seeds
mkdir -p "$R" "$OUT"
A=${CONFIG_ARGS:-}
RUNS=${RUNS:-posa:1 posa:2 uniform:0 uniform:1 uniform:2}
COND=${CONDITIONS-basic}   # empty: no evaluation
declare -A VARIANT=(
  [posa]=""
  # no anchor supervision at all (focal, contrastive and keypoint losses off) and M = 1: the
  # maps, the keypoints and the grasp head's pooling see untrained anchor logits
  [uniform]="--config.model.refine=none --config.loss.use_anchor_loss=False --config.loss.keypoint_weight=0.0"
  # the updates at the config's batch: 16, 32 or 64 epochs, or 16 at 3x the learning rate
  [e16]="--config.train.num_epochs=16.0"
  [e32]="--config.train.num_epochs=32.0"
  [e64]="--config.train.num_epochs=64.0"
  [lr3]="--config.train.num_epochs=16.0 --config.optim.lr=3e-3"
)
NAME=gpu_seeds
source experiments/gpu_stages.sh   # stamp, left, pack
compgen -G "$W/data/*/*/episodes.json" > /dev/null \
  || { stamp "no data under $W/data: run experiments/gpu_grasp.sh on this machine first"; pack; exit 1; }
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$R/device.txt" 2>&1
git rev-parse HEAD > "$R/commit.txt" 2>/dev/null || true
for run in $RUNS; do
  v=${run%%:*}
  [ -n "${VARIANT[$v]+x}" ] || { stamp "unknown variant $v (valid: ${!VARIANT[*]})"; pack; exit 1; }
done
n=$(wc -w <<< "$RUNS")
export XLA_PYTHON_CLIENT_MEM_FRACTION=$(python3 -c "print(round(0.9 / $n, 3))")
# max_seconds counts from a training's loop, not its process: its start-up (imports, packing
# the split, the init's compile) and its last save come on top, STARTUP seconds (default 75).
# It is worked out when each run starts, so a run started later gets that much less.
train_seconds() { echo "${TRAIN_SECONDS:-$(( $(left) - ${EVAL_RESERVE:-120} - ${STARTUP:-75} ))}"; }
stamp "train $n runs side by side (at most $(train_seconds) s each; memory fraction $XLA_PYTHON_CLIENT_MEM_FRACTION)"
# a copy of the logs into $OUT every minute, so a call cut short still returns how far they got
( while sleep 60; do snapshot; done ) &
snapshots=$!
# the first run of each variant starts alone and compiles; the others start once it has taken
# its first step and load its programs from the compile cache (six runs compiling at once on
# a bare H100 took 260 s to their first steps, against 29 s from the cache)
pids=() firsts=() seen=" "
start_run() {
  local v=${1%%:*} s=${1##*:} name=${1%%:*}_s${1##*:}
  python -m posa_jax.train --config configs/gpu_grasp.py --workdir "$W/runs/$name" $A \
    ${VARIANT[$v]} --config.seed="$s" --config.data.dir="$W/data" \
    --config.train.max_seconds="$(train_seconds)" >> "$R/train_$name.log" 2>&1 &
  pids+=($!)
}
for run in $RUNS; do
  v=${run%%:*}
  [[ "$seen" == *" $v "* ]] && continue
  seen+="$v "
  start_run "$run"
  firsts+=("$run:${pids[-1]}")
done
for f in "${firsts[@]}"; do   # until each first run has stepped (or stopped)
  name=${f%:*} pid=${f##*:}
  name=${name%%:*}_s${name##*:}
  while kill -0 "$pid" 2>/dev/null && ! grep -q "first step done" "$R/train_$name.log" \
      && [ "$(left)" -gt 0 ]; do sleep 2; done
done
started=" ${firsts[*]%:*} "
stamp "the first run of each variant has stepped (or stopped): starting the other $(( n - ${#firsts[@]} ))"
for run in $RUNS; do
  [[ "$started" == *" $run "* ]] || start_run "$run"
done
wait "${pids[@]}"
kill "$snapshots" 2>/dev/null
stamp "trainings done"
# the finished runs' exported weights (config, statistics, params: a few MB each) come back
# too, so a later call can judge them in other conditions without training them again
exports=$(for run in $RUNS; do d=${run%%:*}_s${run##*:}/export; [ -d "$W/runs/$d" ] && echo "$d"; done)
[ -n "$exports" ] && tar -C "$W/runs" -czf "$OUT/exports.tgz.part" $exports \
  && mv "$OUT/exports.tgz.part" "$OUT/exports.tgz"
pack
for cond in ${COND//,/ }; do
  [ "$(left)" -gt 30 ] || break
  stamp "evaluate $cond (at most $(left) s)"
  for run in $RUNS; do
    name=${run%%:*}_s${run##*:}
    grep '"finished"' "$R/train_$name.log" 2>/dev/null | tail -n 1 | grep -q true \
      || { stamp "$name: training not finished: run the same call again"; continue; }
    [ -f "$R/eval_${cond}_$name/results.json" ] && continue   # done by an earlier call
    timeout "$(left)" python -m posa_jax.evaluate --config configs/gpu_grasp.py $A \
      --checkpoint "$W/runs/$name" --conditions "$cond" \
      --output "$R/eval_${cond}_$name" > "$R/eval_${cond}_$name.log" 2>&1 &
  done
  wait
  pack
done
stamp "done"
pack
