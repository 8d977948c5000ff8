#!/usr/bin/env bash
# How many updates does the GPU policy need? configs/gpu_grasp.py (batch 128) trained side by
# side on one card, on one set of demos, for 16, 32 and 64 epochs (e16, e32, e64) and for 16 at
# 3x the learning rate (lr3), then each one's 100 basic episodes: the updates table of
# docs/grasp.md (experiments/results/gpu/updates_h200_12626fd/, where e16 came from
# gpu_grasp.sh's own training of the 16-epoch config of that commit).
#
#   source scripts/device_env.sh && OUT=/tmp/out CALL=520 bash experiments/gpu_updates.sh
#
# The same command again on the same warm machine goes on where the last one stopped: the
# demos stay, each training resumes from its checkpoint, and a finished one is evaluated.
# Variables: OUT (results), CALL (seconds for this call, default 520), RUNS (gpu_seeds.sh's
# variant:seed words, default "e16:0 e32:0 e64:0 lr3:0"), EVAL_RESERVE (seconds kept for the
# evaluations, default 0: the first call only trains), CONDITIONS (default basic; empty: none).
set -uo pipefail
: "${OUT:?set OUT}"
T0=$(date +%s)
CALL=${CALL:-520}
# the demos (kept on a warm machine: a second call finds them and goes straight on)
BUDGET=200 STAGES="" bash experiments/gpu_grasp.sh || exit 1
used=$(( $(date +%s) - T0 ))
RUNS=${RUNS:-e16:0 e32:0 e64:0 lr3:0} BUDGET=$(( CALL - used )) EVAL_RESERVE=${EVAL_RESERVE:-0} \
  CONDITIONS=${CONDITIONS-basic} bash experiments/gpu_seeds.sh
