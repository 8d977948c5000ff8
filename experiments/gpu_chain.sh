#!/usr/bin/env bash
# One GPU run of the whole chain for a config: demos -> RLDS -> training -> evaluation.
# Every stage is skipped when its output already exists, so running it again on the same
# machine continues (training resumes from its newest checkpoint).
#
#   CONFIG=configs/sim_grasp.py RUN=runs/grasp TRAIN_SECONDS=300 \
#     EVAL="--conditions basic,unseen_lighting --trials 100" bash experiments/gpu_chain.sh
#
# Variables: CONFIG, RUN (workdir), DATA (data dir, default runs/data), GEN_ARGS / TRAIN_ARGS
# (extra --config.* flags), TRAIN_SECONDS (time budget of this call's training), EVAL (flags
# for posa_jax.evaluate; empty = no evaluation), RESULTS (where logs, plots and tables are
# copied, default $RUN/results), DIAGNOSE (seconds for posa_jax/diagnose.py on the
# DIAGNOSE_SPLIT split, default val, after the evaluation: chunk errors, anchor-map quality, a
# short closed loop in evaluation scenes and in the demos' own; default 120, 0 = skip; its
# failure does not stop the chain).
set -uo pipefail
: "${CONFIG:?set CONFIG}" "${RUN:?set RUN}"
DATA=${DATA:-runs/data}
RESULTS=${RESULTS:-$RUN/results}
mkdir -p "$RESULTS"
log() { echo "[chain $(date +%H:%M:%S)] $*"; }
# Each stage logs to a file in $RESULTS (kept whole even when a limit kills the stage); the
# console gets a digest: progress bars thinned to every 20th update, TFDS chatter dropped.
show() { tr '\r' '\n' <"$1" | grep -v 'Generating\|Shuffling\|examples/s\|^\s*$' \
  | awk '/step\/s|it\/s|s\/it/ {n++; if (n % 20) next} {print}' | tail -n 60; }
name=$(python - "$CONFIG" ${GEN_ARGS:-} <<'PY'
import importlib.util, sys
spec = importlib.util.spec_from_file_location("c", sys.argv[1]); m = importlib.util.module_from_spec(spec)
spec.loader.exec_module(m); c = m.get_config()
for a in sys.argv[2:]:
    if a.startswith("--config.data.name="): c.data.name = a.split("=", 1)[1]
print(c.data.name)
PY
)
name=${name##*$'\n'}  # the last line: imports may print before it
if [ ! -d "$DATA/$name" ]; then
  log "generating $name into $DATA"
  python -m posa_jax.data.generate --config "$CONFIG" --config.data.dir="$DATA" ${GEN_ARGS:-} \
    >"$RESULTS/generate.log" 2>&1; rc=$?; show "$RESULTS/generate.log"; [ $rc = 0 ] || exit 1
else
  log "dataset $DATA/$name exists"
fi
log "training $RUN for at most ${TRAIN_SECONDS:-0} s"
python -m posa_jax.train --config "$CONFIG" --workdir "$RUN" --config.data.dir="$DATA" \
  --config.train.max_seconds="${TRAIN_SECONDS:-0}" ${TRAIN_ARGS:-} >"$RESULTS/train.log" 2>&1
rc=$?; show "$RESULTS/train.log"; [ $rc = 0 ] || exit 1
python - "$RUN" "$RESULTS" <<'PY'
import json, os, sys
from posa_jax import viz
hist = json.load(open(os.path.join(sys.argv[1], "train_history.json")))
viz.loss_curves(hist, os.path.join(sys.argv[2], "loss.png"), os.path.basename(sys.argv[1]))
print("[chain] last:", json.dumps(hist[-1]) if hist else None)
PY
if [ -n "${EVAL:-}" ]; then
  log "evaluating: $EVAL"
  python -m posa_jax.evaluate --config "$CONFIG" --checkpoint "$RUN" --output "$RESULTS/eval" \
    $EVAL >"$RESULTS/evaluate.log" 2>&1; rc=$?; show "$RESULTS/evaluate.log"; [ $rc = 0 ] || exit 1
fi
if [ "${DIAGNOSE:-120}" -gt 0 ]; then
  log "diagnosing (at most ${DIAGNOSE:-120} s)"
  timeout "${DIAGNOSE:-120}" python -m posa_jax.diagnose --checkpoint "$RUN" \
    --data-dir "$DATA" --split "${DIAGNOSE_SPLIT:-val}" --episodes 5 --scenes 2 --no-expert \
    --demo-scenes --expert-draws "${EXPERT_DRAWS:-4}" \
    --out "$RESULTS/diagnose.json" >"$RESULTS/diagnose.log" 2>&1 || log "diagnose: rc $?"
  tail -n 4 "$RESULTS/diagnose.log"
fi
log "done"
