#!/usr/bin/env bash
# Every GPU number quoted in the README, in one run on one card (about 10 minutes):
#   1. experiments/bench_sim.py     MJX physics steps/s at 1024 and 4096 envs
#   2. experiments/bench_policy.py  paper config: encoders vs PyTorch, policy call, train step
#      experiments/bench_train.py   sim_grasp: device step vs host data vs the training loop
#   3. experiments/gpu_chain.sh     sim_grasp: demos -> RLDS -> training -> 5-condition eval
#   4. posa_jax.evaluate --tasks    stage tables of that policy on the long-horizon/spatial tasks
# Results go to $RESULTS (default experiments/results/gpu); logs beside them. Each stage has a
# time limit (seconds: T_SIM, T_POLICY, T_TRAIN, T_CHAIN, T_TASKS) so one slow stage cannot
# starve the rest; a stage that runs out keeps what it wrote. PACK=FILE keeps a .tgz of $R up to
# date (a device call brings back only a few files). Run again on the same machine to continue
# the training (it resumes) and re-evaluate.
# Seen on one H100 (Dec 2026): pip install of the carried wheels ~15 s; bench_sim 158 s;
# bench_policy: encoders (ours + PyTorch, bf16 + fp32) 47 s, the paper policy's batch-1 and
# batch-32 calls compile in ~20 s each; bench_train: parameter init 56 s (its compile), train
# step compile 58 s, so T_TRAIN needs more than ~180 s to reach its throughput phases.
# On one H200 (a7d1941): 300 demos generated in 32 s, training 33 s to its first step then
# 45-59 steps/s at batch 64 (6000 steps in 185 s, the first validation + checkpoint ~27 s), the
# 5-condition evaluation 69 s of rollouts (two compiles: basic and unseen_objects) and 187 s
# for the whole evaluate command; the chain 461 s. Calls of at most 10 minutes:
#   T_SIM=0 T_POLICY=0 T_TASKS=0 T_CHAIN=560 TRAIN_SECONDS=250 EVAL="--trials 34" \
#     bash experiments/gpu_results.sh     # up to 6000 steps + 5 conditions x >= 100 trials
#   T_SIM=0 T_POLICY=0 T_TASKS=0 T_CHAIN=540 TRAIN_SECONDS=260 EVAL="--conditions basic --trials 10" \
#     DIAGNOSE=90 DIAGNOSE_SPLIT=train TRAIN_ARGS="--config.train.num_steps=20000 \
#     --config.optim.total_steps=20000 --config.optim.warmup_steps=500 \
#     --config.optim.anchor_warmup_steps=1000 --config.train.checkpoint_every=5000 \
#     --config.train.val_every=5000" bash experiments/gpu_results.sh   # does it read the scene?
#   T_SIM=0 T_POLICY=0 T_CHAIN=0 T_TASKS=0 T_TRAIN=250 BENCH_TRAIN_ARGS="--config.data.decode_threads=4" \
#     bash experiments/gpu_results.sh     # why sim_grasp trains at 24-59 steps/s: device or host
#   T_SIM=0 T_CHAIN=0 T_TASKS=0 T_POLICY=400 POLICY_ARGS="--only call1,train,call1_unrolled,call1_nocache" \
#     bash experiments/gpu_results.sh     # the paper config's call and train step
set -uo pipefail
cd "$(dirname "$0")/.."
R=${RESULTS:-experiments/results/gpu}
mkdir -p "$R/grasp"
nvidia-smi -L 2>/dev/null || true
stage() { local t=$1 name=$2; shift 2; echo "[gpu] $name (limit ${t} s)"; local s=$SECONDS
  timeout "$t" "$@" >"$R/$name.log" 2>&1; echo "[gpu] $name: rc $? after $((SECONDS - s)) s"
  grep -v "Generating\|Shuffling\|examples/s\|^\s*$" "$R/$name.log" | tail -n "${TAIL:-12}"
  pack; }
# On the device machine only a few files come back: keep one archive of $R, refreshed per stage.
pack() { [ -z "${PACK:-}" ] || tar czf "$PACK" --exclude=videos -C "$R" . ; }
[ "${T_SIM:-80}" -gt 0 ] && stage "${T_SIM:-80}" bench_sim python -m experiments.bench_sim \
  --control-steps 10 --demo-batch 0 --out "$R/bench_sim.json"
[ "${T_POLICY:-140}" -gt 0 ] && stage "${T_POLICY:-140}" bench_policy \
  python -m experiments.bench_policy --repeats 20 ${POLICY_ARGS:-} --out "$R/bench_policy.json"
[ "${T_TRAIN:-0}" -gt 0 ] && stage "$T_TRAIN" bench_train python -m experiments.bench_train \
  --config configs/sim_grasp.py ${BENCH_TRAIN_ARGS:-} --out "$R/bench_train.json"
# GEN_ARGS / TRAIN_ARGS replace the defaults below (300 demos, 6000 steps); EVAL="" skips the
# evaluation (unset: 100 trials per object).
export CONFIG=configs/sim_grasp.py RUN=runs/grasp RESULTS="$R/grasp" EVAL=${EVAL---trials 100}
export GEN_ARGS=${GEN_ARGS:-"--config.generate.demos_per_cell=2 --config.generate.batch_size=300"}
export TRAIN_SECONDS=${TRAIN_SECONDS:-120} TRAIN_ARGS=${TRAIN_ARGS:-"--config.train.num_steps=6000 \
--config.optim.total_steps=6000 --config.optim.warmup_steps=300 \
--config.optim.anchor_warmup_steps=600 --config.train.checkpoint_every=1000 \
--config.train.val_every=1000"}
if [ "${T_CHAIN:-300}" -gt 0 ]; then
  TAIL=40 stage "${T_CHAIN:-300}" chain bash experiments/gpu_chain.sh
  cp "$(ls "$R"/grasp/eval/videos/*.gif 2>/dev/null | head -1)" "$R/grasp/" 2>/dev/null; pack
fi
[ "${T_TASKS:-60}" -gt 0 ] && [ -d runs/grasp/export ] && TAIL=30 stage "${T_TASKS:-60}" tasks python -m posa_jax.evaluate \
  --config configs/sim_tasks.py --checkpoint runs/grasp --tasks ${TASKS:-place_side} \
  --trials 100 --combos all --output "$R/tasks"
echo "[gpu] done in $SECONDS s"
