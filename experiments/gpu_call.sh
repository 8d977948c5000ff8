#!/usr/bin/env bash
# One device call (issue 30) in parts: the paper call and train step under XLA's options, the
# sim_grasp step and its cold start, each part under its own time limit, logs and JSON under
# $OUT.
#
#   source scripts/device_env.sh && OUT=/tmp/out bash experiments/gpu_call.sh
#
# Parts (PARTS, default "P C L S"; about 590 s in all):
#   P. bench_policy: the encoders beside transformers' PyTorch ones, call1, the train step at
#      batch 64, call1_qkv, the train step at 128 (TP s, default 290), the calls' HLO kept;
#   C. call1_qkv with --xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL: the Euler loop
#      itself in the CUDA graph (TC, 70);
#   L. call1_qkv on cuBLASLt, Triton's GEMMs off: the bias adds in the GEMMs' epilogues
#      (the call ran 795 bias and residual add kernels at 6e74ab6) (TL, 70);
#   A. call1_qkv with cuDNN attention in the ViTs only (the default), as it is, then with the
#      step cache's keys padded to 64 before the loop (--key_multiple 64: XLA's split-K padded
#      them at every step at 5f7d03d), then with cuDNN in the flow too, then in the text tower
#      too: cuDNN's padding is to an even length now, not 64 as when all four were slower
#      (3a6611e) (TA s each, default 50; the first TA1, 90);
#   F. the train step at batch 64, then 128, with the flat optimizer (bench_policy --flat): the
#      aim is 1,500 images/s at 64 or the best batch that fits; 128 was cut at 5f7d03d (TF, 330);
#   S. gpu_step.sh stage D with VARIANTS (default flat_cudnn) at batch 512 (TS, 135);
#   K. the same at batch 1024: whether a larger batch lifts the step's rate (TK, 200);
#   X. gpu_step.sh stage D at 512, flat_cudnn (the tokens padded once before each
#      transformer's blocks, config.model.token_multiple 0) against flat_cudnn_pad_each
#      (cuDNN's padding around every attention call, 1), in one process (TX, 260);
#   Y. the paper train step at batch 64 (per-leaf optimizer) with the tokens padded once, then
#      around every call: the pads were about 11 of its 215 ms at 128 (e3a114a) (TY s each,
#      200);
#   R. bench_train, the loop at batch 512: the flat optimizer, cuDNN attention ("auto") in all four
#      transformers, 8 steps per dispatch, against the step alone (TR, 330);
#   B. the cold start (bench_startup: python -m posa_jax.train to its first step, empty
#      cache, sim_grasp at 256, the init on the host), XLA's flags as they are (TW s, 200;
#      the process took 170 s at e3a114a);
#   W. B with XLA's command buffers off: whether the 5.1 s between the step's compile and its
#      first result (at 5f7d03d) is the CUDA graphs' capture at the first run (TW);
#   T. B with --xla_gpu_enable_llvm_module_compilation_parallelism=true: the LLVM modules
#      compiled on several threads (one thread when it is off, XLA's help says); the step's
#      compile is the cold start's critical path (TW).
#   U. gpu_step.sh stages F and G with VARIANTS (default flat_cudnn_vits): the step's rate at
#      512 and the cold start on cuBLAS (Triton's GEMMs off), which decide train's GEMM default
#      on a GPU (TU s each, 200).
#   Q. XLA's command buffers scheduled CONCURRENT (independent kernels may overlap inside the
#      CUDA graph; LHS, the default, orders them) against LHS, each in its own process: the
#      sim step at 512 (gpu_step.sh stage D, flat_cudnn; TQ s each, 150), then the paper call
#      (call1_qkv; TA1 s each). Another project saw a 5x swing on small kernels and 2.2x the
#      peak memory from this flag;
#   M. the sim step at 512 (stage D, flat_cudnn) under MFLAGS, more XLA flags, in its own
#      process: default --xla_gpu_enable_cudnn_layer_norm=true, cuDNN's LayerNorm kernels for
#      XLA's reductions (TQ);
#   V. B with --xla_gpu_autotune_level=1: the GEMM autotuning without its buffer
#      initialisation and correctness checks (4, the default, has both) (TW);
#   H. R with four heads of 32 in CLIP, DINOv2 and the text tower, sim_grasp's shape until
#      the H200 call at adc8847 ran the loop 8% faster with two of 64 (TR);
#   Z. python -m posa_jax.train itself at R's settings (batch 512, the flat optimizer, cuDNN
#      attention in all four transformers, 8 steps per dispatch, the split on the device) from
#      an empty cache for ZSTEPS steps (default 2400), through bench_startup: the cold start
#      and train's own logged loop rate, against R's bench_train loop (TZ s, default 330);
#   B, W, T, V and G log XLA's compile timers and HLO passes; their JSON sums them (xla_log).
#   STARTUP_CONFIG: B, W and T's config (a dry run on a CPU: configs/tiny.py).
# Everything under OUT goes back as one archive, gpu_call.tgz (a call returns at most 8 files).
# BENCH_ARGS: more bench_policy arguments (a dry run on a CPU: PARTS="P C L" BENCH_ARGS=--quick).
set -uo pipefail
: "${OUT:?set OUT}"
cd "$(dirname "$0")/.."
mkdir -p "$OUT" "$OUT/step"
nvidia-smi -L > "$OUT/device.txt" 2>&1
{ git rev-parse HEAD; git status --short; } > "$OUT/commit.txt" 2>/dev/null
s=$SECONDS
want() { [[ " ${PARTS:-P C L S} " == *" $1 "* ]]; }
part() {  # name, limit, command...
  local name=$1 limit=$2; shift 2
  timeout "$limit" "$@" > "$OUT/$name.log" 2>&1
  echo "[gpu_call] $name rc $? at $(( SECONDS - s )) s"
  grep -E "policy call|train step|samples/s|first step|timers|error|Error" "$OUT/$name.log" \
    | tail -n 12
}
want P && part P_policy "${TP:-290}" python -m experiments.bench_policy \
  --only encoders,call1,train,call1_qkv,train_rest --train-batches 64,128 --hlo_dir "$OUT/hlo" \
  --out "$OUT/bench_policy.json" ${BENCH_ARGS:-}
want C && XLA_FLAGS="${XLA_FLAGS:+$XLA_FLAGS }--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL" \
  part C_policy_cmdbuf "${TC:-70}" python -m experiments.bench_policy --only call1_qkv \
  --out "$OUT/bench_policy_cmdbuf.json" ${BENCH_ARGS:-}
want L && XLA_FLAGS="${XLA_FLAGS:+$XLA_FLAGS }--xla_gpu_enable_triton_gemm=false --xla_gpu_enable_cublaslt=true" \
  part L_policy_cublaslt "${TL:-70}" python -m experiments.bench_policy --only call1_qkv \
  --out "$OUT/bench_policy_cublaslt.json" ${BENCH_ARGS:-}
if want A; then  # the first compile on a fresh machine overran 50 s at e3a114a
  part A_call_keys1 "${TA1:-90}" python -m experiments.bench_policy --only call1_qkv \
    --out "$OUT/bench_policy_call_keys1.json" ${BENCH_ARGS:-}
  for m in clip_vision,dino clip_vision,dino,flow clip_vision,dino,text,flow; do
    part "A_call_keys64_${m//,/_}" "${TA:-50}" python -m experiments.bench_policy \
      --only call1_qkv --key_multiple 64 --attention_modules "$m" \
      --out "$OUT/bench_policy_call_keys64_${m//,/_}.json" ${BENCH_ARGS:-}
  done
fi
want F && part F_train_flat "${TF:-330}" python -m experiments.bench_policy \
  --only train,train_rest --train-batches 64,128 --flat --out "$OUT/bench_policy_train_flat.json" \
  ${BENCH_ARGS:-}
want S && OUT="$OUT/step" STAGES=D VARIANTS="${VARIANTS:-flat_cudnn}" TD="${TS:-135}" \
  part S_step "$(( ${TS:-135} + 15 ))" bash experiments/gpu_step.sh
want K && OUT="$OUT/step" STAGES=D BATCHES=1024 VARIANTS="${VARIANTS:-flat_cudnn}" \
  TD="${TK:-200}" part K_step_1024 "$(( ${TK:-200} + 15 ))" bash experiments/gpu_step.sh
# R's and Z's settings: batch 512, the flat optimizer, cuDNN attention in all four transformers
AT_512=(--config "${STARTUP_CONFIG:-configs/sim_grasp.py}" --config.train.init_on_host=True
  --config.train.batch_size=512 --config.optim.flat=True
  --config.model.clip_vision.attention_impl=auto --config.model.dino.attention_impl=auto
  --config.model.text.attention_impl=auto --config.model.flow.attention_impl=auto)
want R && part R_loop_512 "${TR:-330}" python -m experiments.bench_train "${AT_512[@]}" \
  --dispatch=8 --seconds 4 --out "$OUT/bench_train_512.json" ${TRAIN_ARGS:-}
# H: R with four heads of 32 in the 128-wide towers (CLIP, DINOv2, the text), sim_grasp's shape
# before its two heads of 64
HD32=(--config.model.clip_vision.num_heads=4 --config.model.dino.num_heads=4
  --config.model.text.num_heads=4)
want H && part H_loop_512_hd32 "${TR:-330}" python -m experiments.bench_train "${AT_512[@]}" \
  "${HD32[@]}" --dispatch=8 --seconds 4 --out "$OUT/bench_train_512_hd32.json" ${TRAIN_ARGS:-}
want X && mkdir -p "$OUT/step_x" && OUT="$OUT/step_x" STAGES=D VARIANTS=flat_cudnn,flat_cudnn_pad_each TD="${TX:-260}" \
  part X_step_pad "$(( ${TX:-260} + 15 ))" bash experiments/gpu_step.sh
if want Y; then
  for m in 0 1; do
    part "Y_train_tokens$m" "${TY:-200}" python -m experiments.bench_policy --only train \
      --train-batches 64 --token_multiple $m --out "$OUT/bench_policy_train_tokens$m.json" \
      ${BENCH_ARGS:-}
  done
fi
want U && mkdir -p "$OUT/step_u" && OUT="$OUT/step_u" STAGES="F G" \
  VARIANTS="${VARIANTS:-flat_cudnn_vits}" TF="${TU:-200}" TG="${TU:-200}" \
  part U_cublas "$(( 2 * ${TU:-200} + 20 ))" bash experiments/gpu_step.sh
if want Q; then
  for mode in LHS CONCURRENT; do
    flags="${XLA_FLAGS:+$XLA_FLAGS }--xla_gpu_command_buffer_scheduling_mode=$mode"
    mkdir -p "$OUT/step_q_$mode"
    XLA_FLAGS="$flags" OUT="$OUT/step_q_$mode" STAGES=D VARIANTS=flat_cudnn TD="${TQ:-150}" \
      part "Q_step_$mode" "$(( ${TQ:-150} + 15 ))" bash experiments/gpu_step.sh
    XLA_FLAGS="$flags" part "Q_call_$mode" "${TA1:-90}" python -m experiments.bench_policy \
      --only call1_qkv --out "$OUT/bench_policy_call_$mode.json" ${BENCH_ARGS:-}
  done
fi
if want M; then
  mflags=${MFLAGS:---xla_gpu_enable_cudnn_layer_norm=true}
  mkdir -p "$OUT/step_m"
  echo "$mflags" > "$OUT/step_m/flags.txt"
  XLA_FLAGS="${XLA_FLAGS:+$XLA_FLAGS }$mflags" OUT="$OUT/step_m" STAGES=D VARIANTS=flat_cudnn \
    TD="${TQ:-150}" part M_step_flags "$(( ${TQ:-150} + 15 ))" bash experiments/gpu_step.sh
fi
want Z && part Z_train_512 "${TZ:-330}" python -m experiments.bench_startup "${AT_512[@]}" \
  --config.data.loader=device --config.train.steps_per_dispatch=8 --config.train.log_every=200 \
  --runs 1 --steps "${ZSTEPS:-2400}" --timeout "${TZ:-330}" --out "$OUT/bench_Z_train_512.json" \
  ${ZARGS:-}
startup() {  # name, XLA flags: the cold start, sim_grasp at batch 256, the init on the host
  local name=$1 vmod; shift
  vmod=$(python3 -c 'from posa_jax.profiling import XLA_TIMER_VMODULE as v; print(v)')
  XLA_FLAGS="${XLA_FLAGS:+$XLA_FLAGS }$*" TF_CPP_MIN_LOG_LEVEL=0 TF_CPP_VMODULE="$vmod" \
    part "$name" "${TW:-200}" \
    python -m experiments.bench_startup --config "${STARTUP_CONFIG:-configs/sim_grasp.py}" \
    --config.train.init_on_host=True --config.train.batch_size=256 --runs 1 \
    --out "$OUT/bench_$name.json"
}
want B && startup B_startup
want W && startup W_startup_nocmdbuf --xla_gpu_enable_command_buffer=
want V && startup V_startup_autotune1 --xla_gpu_autotune_level=1
want T && startup T_startup_llvm_parallel --xla_gpu_enable_llvm_module_compilation_parallelism=true
tar czf /tmp/gpu_call.tgz -C "$OUT" . && rm -rf "${OUT:?}"/* && mv /tmp/gpu_call.tgz "$OUT/"
echo "[gpu_call] done at $(( SECONDS - s )) s"
