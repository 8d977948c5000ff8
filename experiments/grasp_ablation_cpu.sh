#!/usr/bin/env bash
# The CPU ablation table of the grasping recipe (docs/grasp.md, "Ablations"): the quickstart
# (configs/quickstart.py, 200 demos, 6 epochs at batch 8, 24 held-out basic episodes) with one
# of its changes turned off at a time, each on the same demos and training seed.
#
#   bash experiments/grasp_ablation_cpu.sh                 # every variant below
#   VARIANTS="no_position_code no_shift" bash experiments/grasp_ablation_cpu.sh
#
# Variables: WORK (default runs/ablation; its data/ is generated once and shared), VARIANTS
# (names below; default all), PAR (runs at a time, default 2), ARGS (--config.* for every run),
# TABLE_ONLY=1 (no runs: the table of those in WORK).
# Each run is `python -m posa_jax.quickstart` in WORK/<variant> (resumed if it exists); the
# table of all summaries found goes to WORK/ablation.md and WORK/ablation.json.
set -uo pipefail
W=${WORK:-runs/ablation}
A=${ARGS:-}
declare -A OFF=(
  [full]=""
  [no_position_code]="--config.model.position_code=False"
  [no_keypoints]="--config.model.keypoints=False --config.model.keypoints_3d=False --config.loss.keypoint_weight=0.0"
  [no_shift]="--config.train.shift_pixels=0"
  [no_ema]="--config.train.ema_decay=0.0"
  [no_adaln]="--config.model.flow.adaln=False"
  [no_grasp_head]="--config.model.grasp_head=False --config.model.grasp_teacher=False"
  # the paper's action side: joint targets relative to the state, normalised per chunk step ...
  [joint_per_step]="--config.model.action_mode=joint --config.model.relative_actions=True --config.model.chunk_step_stats=True"
  # ... and with one scale per dimension
  [joint_per_dim]="--config.model.action_mode=joint --config.model.relative_actions=True"
)
ORDER="full no_position_code no_keypoints no_shift no_ema no_adaln no_grasp_head joint_per_step joint_per_dim"
VARIANTS=${VARIANTS:-$ORDER}
for v in $VARIANTS; do
  [ -n "${OFF[$v]+x}" ] || { echo "unknown variant $v; valid: $ORDER" >&2; exit 2; }
done
mkdir -p "$W"
[ "${TABLE_ONLY:-0}" = 1 ] && VARIANTS=""   # only the table of the runs already there
run() {  # variant
  python -m posa_jax.quickstart --config configs/quickstart.py --workdir "$W/$1" \
    --config.data.dir="$W/data" --config.eval.expert=False $A ${OFF[$1]} > "$W/$1.log" 2>&1
  echo "[ablation] $1 rc=$? $(date -u +%T)"
}
first=${VARIANTS%% *}
if [ -n "$first" ]; then
  echo "[ablation] $first (generates the shared demos) $(date -u +%T)"
  run "$first"
fi
rest=${VARIANTS#"$first"}
for v in $rest; do
  while [ "$(jobs -rp | wc -l)" -ge "${PAR:-2}" ]; do sleep 5; done
  echo "[ablation] $v $(date -u +%T)"
  run "$v" &
done
wait
python - "$W" $ORDER <<'EOF'
import json, os, sys
from posa_jax.stats import wilson
work, order = sys.argv[1], sys.argv[2:]
rows = []
for v in order:
    p = os.path.join(work, v, "quickstart_summary.json")
    if not os.path.exists(p):
        continue
    s = json.load(open(p))
    res = json.load(open(os.path.join(s["eval_dir"], "results.json")))
    cell = next(iter(res["policies"].values()))["basic"]
    k, n = int(cell["successes"]), int(cell["trials"])
    lo, hi = wilson(k, n)
    last = s["train"]["last"]
    rows.append(dict(variant=v, successes=k, trials=n, ci95=[round(lo, 3), round(hi, 3)],
                     steps=s["train"]["steps"], train_seconds=round(s["train_seconds"]),
                     val_action=last.get("val_action"),
                     val_grasp_point_cm=last.get("val_grasp_point_cm"),
                     val_grasp_yaw_deg=last.get("val_grasp_yaw_deg")))
json.dump(rows, open(os.path.join(work, "ablation.json"), "w"), indent=1)
with open(os.path.join(work, "ablation.md"), "w") as f:
    f.write("| variant | basic (95% CI) | steps | val action loss |\n|---|---|---|---|\n")
    for r in rows:
        va = "-" if r["val_action"] is None else f"{r['val_action']:.3f}"
        f.write(f"| {r['variant']} | {r['successes']}/{r['trials']} "
                f"({100 * r['ci95'][0]:.0f}-{100 * r['ci95'][1]:.0f}%) | {r['steps']} | {va} |\n")
print(open(os.path.join(work, "ablation.md")).read())
EOF
