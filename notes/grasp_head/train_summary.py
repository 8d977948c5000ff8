"""A run's switches and validation history as one small JSON (experiments/results/grasp_cpu).

    python notes/grasp_head/train_summary.py runs/cpu_grasp/r7 experiments/results/grasp_cpu/train_r7.json
"""
import json, sys
run, out = sys.argv[1], sys.argv[2]
cfg = json.load(open(f"{run}/config.json"))
m, t, lo = cfg["model"], cfg["train"], cfg["loss"]
keys = ["action_mode", "keypoints", "keypoints_3d", "position_code", "oracle", "oracle_yaw",
        "grasp_head", "grasp_frame", "grasp_cameras", "grasp_teacher", "grasp_noise_m",
        "grasp_noise_rad"]
sw = {k: m.get(k) for k in keys}
sw.update(adaln=m["flow"].get("adaln"), keypoint_weight=lo.get("keypoint_weight"),
          grasp_weight=lo.get("grasp_weight"), shift_pixels=t.get("shift_pixels"),
          ema_decay=t.get("ema_decay"), num_steps=t["num_steps"], batch_size=t["batch_size"],
          num_epochs=t.get("num_epochs"))
hist = json.load(open(f"{run}/train_history.json"))
json.dump({"config": sw, "val": [h for h in hist if "val_loss" in h]}, open(out, "w"), indent=1)
