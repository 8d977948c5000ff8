#!/usr/bin/env bash
# One device call: the grasping recipe at GPU scale (configs/gpu_grasp.py), from a bare machine:
# carried wheels -> 600 demos -> training -> evaluation (basic, then the other conditions), with
# every log and result under $OUT (tarred: a device call returns few files).
#
#   source scripts/device_env.sh && OUT=/tmp/out bash experiments/gpu_grasp.sh
#
# Variables: OUT (results), TRAIN_SECONDS (training budget; default: what BUDGET leaves after
# EVAL_RESERVE, 150 s), TRAIN_ARGS (extra --config.* flags), BUDGET (seconds for the whole
# script, default 560: each evaluation gets what is left, and the tarball is rebuilt after
# every stage so a cut call still returns it). A second call on the same warm machine goes on
# where the first stopped: the data is kept, the training resumes from its last checkpoint
# (the schedule is in steps, so a resumed run is the same run) and only the evaluations run
# again. STAGES (default "train basic rest") picks the steps after the data.
set -uo pipefail
: "${OUT:?set OUT}"
W=${WORK:-runs/gpu_grasp}      # workdir; its data/ and the logs (results/) stay for a 2nd call
R=$W/results/gpu_grasp
mkdir -p "$R" "$OUT"
A=${CONFIG_ARGS:-}             # --config.* overrides for every step (a small smoke run on a CPU)
NAME=gpu_grasp
source experiments/gpu_stages.sh   # stamp, left, pack
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$R/device.txt" 2>&1
git rev-parse HEAD > "$R/commit.txt" 2>/dev/null || true
git status --short > "$R/dirty.txt" 2>/dev/null || true
STAGES=${STAGES-train basic rest}   # empty: the demos only
if compgen -G "$W/data/*/*/episodes.json" > /dev/null; then
  stamp "data already here (an earlier call on this machine)"
else
  stamp "generate"
  python -m posa_jax.data.generate --config configs/gpu_grasp.py $A \
    --config.data.dir="$W/data" > "$R/generate.log" 2>&1 \
    || { stamp "generate failed"; pack; exit 1; }
  pack
fi
if [[ " $STAGES " == *" train "* ]]; then
  ts=${TRAIN_SECONDS:-$(( $(left) - ${EVAL_RESERVE:-150} ))}
  stamp "train (at most $ts s)"
  python -m posa_jax.train --config configs/gpu_grasp.py --workdir "$W" $A \
    --config.data.dir="$W/data" --config.train.max_seconds="$ts" ${TRAIN_ARGS:-} \
    >> "$R/train.log" 2>&1
  stamp "train rc $?"
  cp "$W/train_history.json" "$R/" 2>/dev/null
  pack
fi
# evaluate only a finished training (the last train call's summary says so)
grep '"finished"' "$R/train.log" 2>/dev/null | tail -n 1 | grep -q true \
  || { stamp "training not finished: run the same call again"; pack; exit 0; }
if [[ " $STAGES " == *" basic "* ]]; then
  stamp "evaluate basic (at most $(left) s)"
  timeout "$(left)" python -m posa_jax.evaluate --config configs/gpu_grasp.py \
    $A --checkpoint "$W" --conditions basic --output "$R/eval_basic" \
    > "$R/eval_basic.log" 2>&1
  stamp "evaluate basic rc $?"
  pack
fi
if [[ " $STAGES " == *" rest "* ]] && [ "$(left)" -gt 30 ]; then
  stamp "evaluate the other conditions (at most $(left) s)"
  timeout "$(left)" python -m posa_jax.evaluate --config configs/gpu_grasp.py \
    $A --checkpoint "$W" --output "$R/eval_rest" \
    --conditions unseen_background,unseen_lighting,distractors,unseen_objects \
    > "$R/eval_rest.log" 2>&1
  stamp "evaluate rest rc $?"
fi
stamp "done"
pack
