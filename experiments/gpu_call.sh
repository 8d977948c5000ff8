#!/usr/bin/env bash
# One device call (issue 30): the paper call and train step, the call with XLA's loops in
# command buffers, and the sim_grasp step with cuDNN in all four attentions, each part under
# its own time limit, logs and JSON under $OUT.
#
#   source scripts/device_env.sh && OUT=/tmp/out bash experiments/gpu_call.sh
#
# Parts (PARTS, default "P C S"):
#   P. bench_policy: call1, call1_qkv, train at batch 64 (TP s, default 230), the calls' HLO kept;
#   C. the same calls with --xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL (TC, 120);
#   S. gpu_step.sh stage D with VARIANTS (default flat_cudnn) at batch 512 (TS, 200).
set -uo pipefail
: "${OUT:?set OUT}"
cd "$(dirname "$0")/.."
mkdir -p "$OUT"
nvidia-smi -L > "$OUT/device.txt" 2>&1
{ git rev-parse HEAD; git status --short; } > "$OUT/commit.txt" 2>/dev/null
s=$SECONDS
want() { [[ " ${PARTS:-P C S} " == *" $1 "* ]]; }
part() {  # name, limit, command...
  local name=$1 limit=$2; shift 2
  timeout "$limit" "$@" > "$OUT/$name.log" 2>&1
  echo "[gpu_call] $name rc $? at $(( SECONDS - s )) s"
  grep -E "policy call|train step|samples/s|error|Error" "$OUT/$name.log" | tail -n 12
}
want P && part P_policy "${TP:-230}" python -m experiments.bench_policy \
  --only call1,call1_qkv,train --train-batches 64 --hlo_dir "$OUT/hlo" \
  --out "$OUT/bench_policy.json"
want C && XLA_FLAGS="${XLA_FLAGS:+$XLA_FLAGS }--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL" \
  part C_policy_cmdbuf "${TC:-120}" python -m experiments.bench_policy --only call1,call1_qkv \
  --out "$OUT/bench_policy_cmdbuf.json"
want S && OUT="$OUT/step" STAGES=D VARIANTS="${VARIANTS:-flat_cudnn}" TD="${TS:-200}" \
  part S_step "$(( ${TS:-200} + 30 ))" bash experiments/gpu_step.sh
echo "[gpu_call] done at $(( SECONDS - s )) s"
