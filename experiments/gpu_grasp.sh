#!/usr/bin/env bash
# One device call: the grasping recipe at GPU scale (configs/gpu_grasp.py), from a bare machine:
# carried wheels -> 600 demos -> training -> evaluation (basic, then the other conditions), with
# every log and result under $OUT (tarred: a device call returns few files).
#
#   source scripts/device_env.sh && OUT=/tmp/out bash experiments/gpu_grasp.sh
#
# Variables: OUT (results), TRAIN_SECONDS (training budget, default 200), TRAIN_ARGS (extra
# --config.* flags), BUDGET (seconds for the whole script, default 560: each evaluation gets
# what is left, and the tarball is rebuilt after every stage so a cut call still returns it).
set -uo pipefail
: "${OUT:?set OUT}"
mkdir -p "$OUT/gpu_grasp"
R=$OUT/gpu_grasp
t0=$(date +%s)
stamp() { echo "[gpu_grasp +$(( $(date +%s) - t0 ))s] $*" | tee -a "$R/timeline.log"; }
left() { echo $(( ${BUDGET:-560} - ($(date +%s) - t0) )); }
pack() { for f in "$R"/*.log; do [ -f "$f" ] && tr '\r' '\n' < "$f" > "$f.txt" && mv "$f.txt" "$f"; done
         tar -C "$OUT" -czf "$OUT/gpu_grasp.tgz.part" gpu_grasp && mv "$OUT/gpu_grasp.tgz.part" "$OUT/gpu_grasp.tgz"; }
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$R/device.txt" 2>&1
git rev-parse HEAD > "$R/commit.txt" 2>/dev/null || true
git status --short > "$R/dirty.txt" 2>/dev/null || true
stamp "generate"
python -m posa_jax.data.generate --config configs/gpu_grasp.py > "$R/generate.log" 2>&1 \
  || { stamp "generate failed"; pack; exit 1; }
pack
stamp "train (at most ${TRAIN_SECONDS:-200} s)"
python -m posa_jax.train --config configs/gpu_grasp.py --workdir runs/gpu_grasp \
  --config.train.max_seconds="${TRAIN_SECONDS:-200}" ${TRAIN_ARGS:-} > "$R/train.log" 2>&1
stamp "train rc $?"
cp runs/gpu_grasp/train_history.json "$R/" 2>/dev/null
pack
stamp "evaluate basic (at most $(left) s)"
timeout "$(left)" python -m posa_jax.evaluate --config configs/gpu_grasp.py \
  --checkpoint runs/gpu_grasp --conditions basic --output "$R/eval_basic" \
  > "$R/eval_basic.log" 2>&1
stamp "evaluate basic rc $?"
pack
if [ "$(left)" -gt 30 ]; then
  stamp "evaluate the other conditions (at most $(left) s)"
  timeout "$(left)" python -m posa_jax.evaluate --config configs/gpu_grasp.py \
    --checkpoint runs/gpu_grasp --output "$R/eval_rest" \
    --conditions unseen_background,unseen_lighting,distractors,unseen_objects \
    > "$R/eval_rest.log" 2>&1
  stamp "evaluate rest rc $?"
fi
stamp "done"
pack
