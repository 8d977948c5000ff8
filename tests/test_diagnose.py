"""experiments/diagnose_policy.py on the tiny checkpoint: offline chunk numbers on its demo
frames, closed-loop numbers, one JSON with provenance."""

import importlib.util
import json
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_diagnose_policy_writes_offline_and_closed_loop(tiny_checkpoint, tmp_path):
    spec = importlib.util.spec_from_file_location("diagnose_policy",
                                                  ROOT / "experiments" / "diagnose_policy.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "diag.json"
    data = pathlib.Path(tiny_checkpoint).parent / "data"
    mod.main(["--checkpoint", tiny_checkpoint, "--data-dir", str(data), "--split", "train",
              "--episodes", "1", "--samples", "2", "--scenes", "1", "--no-expert", "--out", str(out)])
    res = json.loads(out.read_text())
    off = res["offline"]
    assert off["frames"] >= 1 and off["joint_error_rad"] > 0 and off["spread_between_draws_rad"] > 0
    assert off["demo_joint_change_per_step_rad"] >= 0
    loop = res["closed_loop"]  # the expert's reference is skipped here (CI time): the same
    assert loop["episodes"] >= 1 and 0 <= loop["success_rate"] <= 1  # closed_loop function
    assert loop["median_ee_travel_per_step_m"] >= 0 and loop["mean_path_length_m"] >= 0
    assert loop["closest_to_grasp_point_m"] > 0 and "expert_closed_loop" not in res
    assert res["commit"] and res["device"] and res["relative_actions"] is True
