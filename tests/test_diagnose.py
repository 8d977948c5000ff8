"""posa_jax/diagnose.py on the tiny checkpoint: offline chunk numbers on its demo
frames, closed-loop numbers, one JSON with provenance."""

import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest



def load_module():
    from posa_jax import diagnose
    return diagnose


def test_anchor_scores_closed_form():
    """A map equal to its target scores peak error 0 and hit rate 1; a peak moved by (3, 4)
    patches scores 5 and 0; invalid pairs are left out."""
    mod = load_module()
    target = np.zeros((2, 1, 6, 6))
    target[0, 0, 1, 1] = target[1, 0, 2, 2] = 1.0
    moved = np.zeros_like(target)
    moved[0, 0, 4, 5] = 0.5
    moved[1, 0, 2, 2] = 0.9           # frame 1 is invalid: not counted
    valid = np.array([[True], [False]])
    same = mod.anchor_scores(target, target, valid)
    assert same["pairs"] == 1 and same["peak_error_patches"] == 0 and same["hit_rate"] == 1
    off = mod.anchor_scores(moved, target, valid)
    assert off["peak_error_patches"] == 5.0 and off["hit_rate"] == 0
    assert off["value_at_target"] == 0 and np.isclose(off["map_mean"], 0.5 / 36)
    assert mod.anchor_scores(moved, target, np.zeros((2, 1), bool)) == {"pairs": 0}


def test_image_dependence_tells_a_blind_chunk_from_a_seeing_one():
    """A chunk that ignores the images changes by 0 when they are swapped; one that adds the
    head image's mean changes by exactly the difference of the two episodes' means."""
    mod = load_module()
    rng = np.random.default_rng(0)

    def episode(level):
        return dict(language_instruction="pick", state=rng.normal(size=(40, 17)).astype(np.float32),
                    action=rng.normal(size=(40, 17)).astype(np.float32),
                    head_image=np.full((40, 4, 4, 3), level, np.uint8),
                    wrist_image=np.zeros((40, 4, 4, 3), np.uint8))

    eps = [episode(10), episode(30)]
    tok = lambda texts: np.zeros((len(texts), 3), np.int32)  # noqa: E731
    blind = lambda o, t, r: (jnp.zeros((1, 30, 17)) + o["state"][:, :1, None], None)  # noqa: E731
    seeing = lambda o, t, r: (jnp.zeros((1, 30, 17)) + o["images"][:, 0].mean(), None)  # noqa: E731
    out = mod.image_dependence(blind, tok, eps)
    assert out["frames"] == 1 and out["image_swap_change_rad"] == 0 and out["ratio"] == 0
    assert out["demo_motion_difference_rad"] > 0
    out = mod.image_dependence(seeing, tok, eps)
    assert np.isclose(out["image_swap_change_rad"], 20.0)
    assert mod.image_dependence(blind, tok, eps[:1]) == {"frames": 0}


def test_start_chunk_against_the_mean_of_the_other_episodes():
    """Episodes whose first chunks are the constants 0, 1, 2 (zero state): the leave-one-out
    means miss by 1.5, 0, 1.5 (mean 1); a blind chunk of 1 misses by 1, 0, 1 (ratio 2/3); a
    chunk read off the image (its level) misses by 0. With the expert's resampled chunks, the
    scene_use score against a blind sampler (another episode's chunk)."""
    mod = load_module()

    def episode(level):
        return dict(language_instruction="pick", state=np.zeros((30, 17), np.float32),
                    action=np.full((30, 17), level, np.float32),
                    head_image=np.full((30, 4, 4, 3), level, np.uint8),
                    wrist_image=np.zeros((30, 4, 4, 3), np.uint8))

    eps = [episode(i) for i in range(3)]
    tok = lambda texts: np.zeros((len(texts), 3), np.int32)  # noqa: E731
    blind = lambda o, t, r: (jnp.ones((1, 30, 17)), None)  # noqa: E731
    seeing = lambda o, t, r: (jnp.zeros((1, 30, 17)) + o["images"][:, 0].mean(), None)  # noqa: E731
    out = mod.start_chunk(blind, tok, eps)
    assert np.isclose(out["mean_of_others_error_rad"], 1.0)
    assert np.isclose(out["policy_error_rad"], 2 / 3) and np.isclose(out["ratio"], 2 / 3)
    # another episode's chunk misses by |i - j| over the 6 ordered pairs: 8 / 6
    assert np.isclose(out["other_episode_error_rad"], 4 / 3) and "scene_use" not in out
    out = mod.start_chunk(seeing, tok, eps)
    assert out["policy_error_rad"] == 0 and out["ratio"] == 0
    assert mod.start_chunk(blind, tok, eps[:1]) == {"episodes": 1}
    # an expert resampled 0.5 off the demo in every draw: floor 0.5; the image-reading chunk
    # scores scene_use (4/3 - 0) / (4/3 - 1/2) = 1.6, the constant one (4/3 - 2/3) / (5/6) = 0.8
    resampled = np.full((2, 3, 30, 7), 0.5, np.float32) + np.arange(3)[None, :, None, None]
    out = mod.start_chunk(seeing, tok, eps, resampled)
    assert np.isclose(out["expert_resampled_error_rad"], 0.5) and out["expert_draws"] == 2
    assert np.isclose(out["scene_use"], 1.6)
    assert np.isclose(mod.start_chunk(blind, tok, eps, resampled)["scene_use"], 0.8)


@pytest.mark.slow
def test_diagnose_policy_writes_offline_and_closed_loop(tiny_checkpoint, tmp_path):
    mod = load_module()
    out = tmp_path / "diag.json"
    data = pathlib.Path(tiny_checkpoint).parent / "data"
    # the closed loop in the demo's own scene (batch 1: the cheapest rollout to compile); the
    # evaluation scenes take the same closed_loop function
    mod.main(["--checkpoint", tiny_checkpoint, "--data-dir", str(data), "--split", "train",
              "--episodes", "1", "--samples", "2", "--scenes", "0", "--demo-scenes",
              "--prefix-steps", "10", "--draws", "2", "--flow-steps", "4", "--out", str(out),
              "--demo-condition", "unseen_lighting"])
    res = json.loads(out.read_text())
    # the demo's scene in held-out lighting (the tiny world has no distractors to redraw)
    assert res["demo_scene_change"] == {"condition": "unseen_lighting", "new_distractors": None}
    # the task map at the first frame of each rollout against the demo's grasp point
    first = res["demo_scenes_anchors"]
    assert first["task"]["pairs"] >= 1 and 0 <= first["task"]["hit_rate"] <= 1
    assert res["flow_steps"] == 4
    # the closed loop inpainted 10 steps of each previous chunk, two noise draws of the scene
    assert res["prefix_steps"] == 10 and res["prefix_schedule"] == "exp"
    off = res["offline"]
    assert off["frames"] >= 1 and off["joint_error_rad"] > 0 and off["spread_between_draws_rad"] > 0
    assert off["demo_joint_change_per_step_rad"] >= 0
    task = res["task_space"]
    assert task["frames"] == off["frames"] and task["joints_error_mm"] > 0
    assert task["channel_error_mm"] >= task["channel_height_error_mm"] >= 0
    loop = res["demo_scenes_closed_loop"]
    assert loop["episodes"] == 2 and 0 <= loop["success_rate"] <= 1
    assert loop["median_ee_travel_per_step_m"] >= 0 and loop["mean_path_length_m"] >= 0
    assert loop["closest_to_grasp_point_m"] > 0 and set(loop["ee_from_demo_m"]) == {
        "5", "10", "30", "60"} and min(loop["ee_from_demo_m"].values()) >= 0
    assert 0 <= loop["gripper"]["closed_episodes"] <= 1
    near = loop["close_nearest"]
    assert near["closes"] == near["target"] + near["distractor"] + near["neither"] <= 2
    assert set(loop["post_grasp"]) >= {"grasps", "held_as_demo", "held_otherwise"}
    assert set(loop["close_height"]) >= {"closes", "tcp_above_demo_mm", "successful", "failed"}
    assert set(res["gripper_timing"]) == {"close_step_late_by", "starts_closed_after_close",
                                          "planned_rise_after_close_m",
                                          "demo_rise_after_close_m"}
    # synthetic demo images are not renders of their scene: the check says so
    assert loop["first_frame_error"] > 10
    assert "closed_loop" not in res and "expert_closed_loop" not in res  # --scenes 0
    assert res["commit"] and res["device"] and res["relative_actions"] is True
    anc = res["anchors"]
    assert 0 <= anc["refine_weight_mean"] <= 1 and anc["refine"]
    assert anc["end"]["pairs"] >= 1 and 0 <= anc["end"]["hit_rate"] <= 1
    assert res["image_dependence"]["frames"] == 0  # one episode: no pair to swap
    assert res["start_chunk"] == {"episodes": 1}   # nor another episode to average


def test_first_chunk_change_on_the_tiny_checkpoint(tiny_checkpoint, tmp_path, capsys):
    """notes/overfit_scenes/first_chunk_change_cpu.py: its two measures in closed form, then one
    demo of the tiny run in its scene and under held-out lighting (the tiny world has no distractors)."""
    from notes.overfit_scenes import first_chunk_change_cpu as mod
    a = np.zeros((2, 3, 4))
    a[0, 0] = 3.0
    b = a.copy()
    b[0, 0, 0] += 4.0 * 3.0 * 2   # ||a[mask]|| = 6, ||b - a|| = 24
    mask = np.zeros((2, 3), bool)
    mask[0, 0] = True
    assert mod.relative_change(a, b, mask) == pytest.approx(4.0)
    assert mod.relative_change(a, a, ~mask) == 0.0
    assert np.isnan(mod.relative_change(a, b, np.zeros_like(mask)))   # no patch to compare
    assert mod.jaccard(np.array([1, 1, 0, 0], bool), np.array([0, 1, 1, 0], bool)) == 1 / 3
    assert mod.jaccard(np.zeros(3, bool), np.zeros(3, bool)) == 1.0
    assert mod.mean_of_defined([1.0, np.nan, 3.0]) == 2.0
    v = np.zeros((1, 4, 4, 3), np.uint8)
    w = v.copy()
    w[0, 3, 0, 1] = 12                                   # one pixel of patch (1, 0) on a 2x2 grid
    changed, mean = mod.patch_pixel_change(v, w, 2)
    np.testing.assert_array_equal(changed, [[False, False, True, False]])
    np.testing.assert_allclose(mean, [[0, 0, 1.0, 0]])   # 12 over the patch's 4 x 3 values
    assert np.isnan(mod.mean_of_defined([np.nan, np.nan]))
    run = pathlib.Path(tiny_checkpoint)
    out = tmp_path / "fcc.json"
    assert mod.main(["--runs", str(run.parent), "--data-dir", str(run.parent / "data"),
                     "--names", run.name, "--change", "unseen_lighting", "--episodes", "1",
                     "--out", str(out)]) == 0
    r = json.loads(out.read_text())["runs"][run.name]
    assert r["demos"] == 1 and r["refine_gate"] == "soft" and 0 < r["kept"] <= 1
    assert 0 <= r["kept_jaccard"] <= 1 and 0 < r["gate_mean"] < 1
    assert r["chunk_noise"] > 0 and r["chunk_change"] > 0   # other noise, other light: moved
    assert r["token_change_kept"] > 0                      # the light reaches the tokens
    assert r["same_kept"] in (0.0, 1.0) and r["refine_mask_input"] is False
    assert r["kept_redrawn"] > 0 and r["pixel_change_kept"] > 0   # the light changes pixels
    assert (r["chunk_change_same_kept"] == r["chunk_change"] if r["same_kept"]
            else np.isnan(r["chunk_change_same_kept"]))
    with pytest.raises(SystemExit):
        mod.main(["--runs", str(run.parent), "--data-dir", "x", "--names", "nothing"])
    assert "no trained run(s) ['nothing']" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        mod.main(["--runs", str(run.parent), "--data-dir", "x", "--names", run.name,
                  "--change", "training_scene"])
    assert "--change 'training_scene'; valid: new_distractors" in capsys.readouterr().err


def test_diagnose_policy_rejects_bad_arguments(capsys):
    with pytest.raises(SystemExit):
        load_module().main(["--checkpoint", "nowhere", "--data-dir", "nowhere",
                            "--flow-steps", "-1"])
    assert "--flow-steps=-1" in capsys.readouterr().err
    for bad, msg in ((["--new-distractors", "-2", "--demo-scenes"], "--new-distractors=-2"),
                     (["--demo-condition", "distractors"], "add --demo-scenes"),
                     (["--demo-condition", "foggy", "--demo-scenes"], "invalid choice: 'foggy'")):
        with pytest.raises(SystemExit):
            load_module().main(["--checkpoint", "nowhere", "--data-dir", "nowhere", *bad])
        assert msg in capsys.readouterr().err


def test_prefix_weights_closed_form():
    """hard: 1 on the first p steps; linear: 1 - i / p; exp (real-time chunking, no delay):
    c (e^c - 1) / (e - 1), c = (p - i) / (p + 1); all 0 from step p on."""
    from posa_jax.policies import prefix_weights
    np.testing.assert_array_equal(prefix_weights("hard", 3, 6), [1, 1, 1, 0, 0, 0])
    np.testing.assert_allclose(prefix_weights("linear", 4, 6), [1, 0.75, 0.5, 0.25, 0, 0])
    c = np.array([3, 2, 1]) / 4
    np.testing.assert_allclose(prefix_weights("exp", 3, 5),
                               list(c * np.expm1(c) / np.expm1(1)) + [0, 0], rtol=1e-6)
    assert not prefix_weights("exp", 0, 5).any()
    w = prefix_weights("exp", 20, 30)
    assert (np.diff(w[:21]) < 0).all() and 0.8 < w[0] < 1


def test_prefix_inpainting_keeps_the_committed_actions(tiny_checkpoint):
    """LearnedPolicy(prefix_steps=p, "hard"): ``committed`` hands the next chunk the previous one's
    actions from step ``replan_every`` on (none for the first chunk, t = 0), and a chunk
    sampled with them comes back (decoded, relative to a new state) with those p actions
    unchanged and the others sampled; all-zero weights give the plain chunk."""
    from posa_jax import loading
    from posa_jax.data import rlds
    from posa_jax.sim.defaults import sim_config
    from posa_jax.sim.env import GraspEnv
    mod = load_module()
    cfg, folder = loading.load_checkpoint(tiny_checkpoint)
    sc = sim_config()
    sc.image_size = 32
    env = GraspEnv(sc)
    with pytest.raises(ValueError, match="prefix_steps=21 must be in"):
        loading.build_learned(cfg, folder, env, 10, (21, "exp"))
    with pytest.raises(ValueError, match="unknown prefix schedule 'soft'; valid: exp"):
        loading.build_learned(cfg, folder, env, 10, (8, "soft"))
    # -1 (the default): all the actions left of the previous chunk
    assert loading.build_learned(cfg, folder, env, 10).policy.prefix == 20
    assert loading.build_learned(cfg, folder, env, 30, (-1, "exp")).policy.prefix == 0
    pol, params, tok = loading.build_learned(cfg, folder, env, 10, (8, "hard")).parts()
    ep = rlds.load_dataset(str(pathlib.Path(tiny_checkpoint).parent / "data"), split="train")[0]
    prev = jnp.asarray(ep["action"][None, :30])          # a "previous chunk" [1, 30, 17]
    prev = prev.at[..., -1].set(jnp.arange(30) % 3 == 0)  # binary gripper commands
    known, w = pol.committed(prev, 10)
    np.testing.assert_array_equal(known[0, :20], prev[0, 10:])
    np.testing.assert_array_equal(known[0, 20:], jnp.repeat(prev[:, -1], 10, axis=0))
    assert w.shape == (1, 30, 1) and w[0, :, 0].tolist() == [1.0] * 8 + [0.0] * 22
    assert not pol.committed(prev, 0)[1].any()
    obs = mod.frame_obs(ep, 5)
    tokens = jnp.asarray(tok([ep["language_instruction"]]))
    fn = jax.jit(pol.chunk)
    key = jax.random.PRNGKey(3)
    acts, _ = fn(params, obs, tokens, key, known, w)
    np.testing.assert_allclose(acts[0, :8], known[0, :8], atol=1e-4)
    assert np.abs(acts[0, 8:, :-1] - known[0, 8:, :-1]).max() > 1e-3
    plain, _ = fn(params, obs, tokens, key, known, 0 * w)
    np.testing.assert_allclose(plain, jax.jit(pol.chunk)(params, obs, tokens, key)[0],
                               atol=1e-5)


def test_runs_on_other_data_do_not_share_a_compiled_rollout(tiny_checkpoint, tmp_path):
    """The rollout bakes a policy's dataset statistics in, so ``arch_key`` (policies with one
    key share one compiled rollout in ``evaluate.Evaluator``) holds their digest: the same
    checkpoint copied with one statistic changed gets another key, an unchanged copy the same."""
    import shutil
    from posa_jax import loading
    from posa_jax.sim.defaults import sim_config
    from posa_jax.sim.env import GraspEnv
    sc = sim_config()
    sc.image_size = 32
    env = GraspEnv(sc)
    cfg, folder = loading.load_checkpoint(tiny_checkpoint)
    same, other = tmp_path / "same", tmp_path / "other"
    shutil.copytree(folder, same)
    shutil.copytree(folder, other)
    stats = json.load(open(other / "norm_stats.json"))
    stats["state"]["mean"][0] += 0.5
    json.dump(stats, open(other / "norm_stats.json", "w"))
    key = loading.build_learned(cfg, folder, env, 10).arch_key
    assert loading.build_learned(cfg, str(same), env, 10).arch_key == key
    assert loading.build_learned(cfg, str(other), env, 10).arch_key != key
