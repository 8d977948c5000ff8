"""posa_jax/closed_loop_checks.py: the closed-loop numbers of posa_jax.diagnose in closed
form (gripper events, post-grasp plans, close heights), and the demos' scenes rebuilt from their
metadata, as recorded or changed (another condition, redrawn distractors)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from posa_jax import closed_loop_checks as clc, diagnose


def test_gripper_events_closed_form():
    """Episode 0 closes at step 2 on an object (fingers stop at 6 cm) and opens at step 10, a
    replan step of replan=5; episode 1 closes on nothing (fingers reach 0); episode 2 never
    closes; episode 3 grasps and holds until it ends, then is frozen open (not counted)."""
    t_len = 14
    grip = np.zeros((t_len, 4))
    opening = np.full((t_len, 4), 0.09)
    grip[2:10, 0] = 1
    opening[3:10, 0] = 0.06
    grip[4:, 1] = 1
    opening[5:, 1] = 0.0005
    grip[1:9, 3] = 1
    opening[2:9, 3] = 0.03
    out = clc.gripper_events(grip, opening, np.array([t_len, t_len, t_len, 9]), replan=5)
    assert out["closed_episodes"] == 0.75 and out["grasped_episodes"] == 0.5
    assert out["reopened_after_grasp"] == 0.5 and out["reopen_on_replan_step"] == 1.0
    assert np.isclose(out["mean_first_close_step"], (2 + 4 + 1) / 3)
    # heights: episode 0 rises 6 cm after its grasp (step 6) but only after reopening at 10;
    # episode 3 rises 6 cm while closed; so 1 of 2 grasping episodes lifted, none lowered
    z = np.full((t_len, 4), 0.2)
    z[11:, 0] = 0.26
    z[7:, 3] = 0.26
    out = clc.gripper_events(grip, opening, np.array([t_len, t_len, t_len, 9]), 5, ee_z=z)
    assert out["lifted_after_grasp"] == 0.5 and out["lowered_after_grasp"] == 0
    z[8:, 0] = 0.1                                   # episode 0 sinks 10 cm before reopening
    out = clc.gripper_events(grip, opening, np.array([t_len, t_len, t_len, 9]), 5, ee_z=z)
    assert out["lowered_after_grasp"] == 0.5
    none = clc.gripper_events(np.zeros((5, 2)), np.full((5, 2), 0.09), np.array([5, 5]), 10)
    assert none["grasped_episodes"] == 0 and none["reopened_after_grasp"] is None


def test_post_grasp_plans_closed_form():
    """Three episodes grasp at step 4 (closed from 0, fingers stopped at 6 / 6 / 3 cm); the
    first replan after it is step 5 (replan=5). Their chunks planned there end 8 / 1 / 8 cm
    above the TCP (a stand-in height function: the first joint target is the height), keep
    closed / reopen / keep closed; episode 0 then rises 6 cm. Episode 3 never grasps; episode
    4 grasps but ends before a replan."""
    t_len, b, k = 12, 5, 6
    grip = np.ones((t_len, b))
    grip[:, 3] = 0
    opening = np.tile([0.06, 0.06, 0.03, 0.09, 0.06], (t_len, 1))
    z = np.full((t_len, b), 0.02)
    z[7:, 0] = 0.08
    plan = np.ones((t_len, b, k, 17))
    plan[5, :, -1, 9] = [0.10, 0.03, 0.10, 0.10, 0.10]
    plan[5, 1, 2, -1] = 0
    height = lambda q: np.asarray(q)[:, 0]  # noqa: E731
    ended = np.array([t_len, t_len, t_len, t_len, 5])
    out = clc.post_grasp_plans(grip, opening, plan, z, ended, 5, height)
    assert out == dict(grasps=3, plans_lift=2 / 3, plans_closed=2 / 3, lifted=1 / 3)
    # held as the demo held it: within 2 mm of the demo's 6.1 cm (episodes 0 and 1)
    out = clc.post_grasp_plans(grip, opening, plan, z, ended, 5, height,
                               hold_opening=[0.061, 0.061, 0.061, 0.061, None])
    assert out["held_as_demo"] == dict(grasps=2, plans_lift=0.5, plans_closed=0.5, lifted=0.5)
    assert out["held_otherwise"] == dict(grasps=1, plans_lift=1.0, plans_closed=1.0, lifted=0.0)
    yaw = np.zeros((t_len, b))
    yaw[4] = np.radians([10, 30, 80, 0, 0])  # at the grasp step
    out = clc.post_grasp_plans(grip, opening, plan, z, ended, 5, height,
                               hold_opening=[0.061] * 4 + [None], yaw_err=yaw)
    assert np.isclose(out["yaw_error_deg"], 40) and np.isclose(
        out["held_as_demo"]["yaw_error_deg"], 20) and np.isclose(
        out["held_otherwise"]["yaw_error_deg"], 80)
    none = clc.post_grasp_plans(grip * 0, opening, plan, z, ended, 5, height,
                                hold_opening=[None] * 5)
    assert none["grasps"] == 0 and none["plans_lift"] is None
    assert none["held_as_demo"]["grasps"] == 0


def test_close_heights_closed_form():
    """Episode 0 commands its close at step 6, its TCP 5 cm up after falling 1 cm a step, the
    joint targets of that step at 3 cm (a stand-in height function: the first joint target);
    its demo closed at step 3 with the TCP at 2 cm and targets at 2.5 cm. Episode 1 never
    closes; episode 2 closes and succeeds, exactly at its demo's height."""
    t_len, b, k = 10, 3, 5
    grip = np.zeros((t_len, b))
    grip[6:, 0] = 1
    grip[2:, 2] = 1
    z = np.tile((0.10 - 0.01 * np.arange(t_len, dtype=np.float32))[:, None], (1, b))
    plan = np.zeros((t_len, b, k, 17))
    plan[6, 0, 1, 9] = 0.03
    plan[2, 2, 2, 9] = 0.09
    act = np.zeros((8, 17))
    act[3:, -1] = 1
    act[3, 9] = 0.025
    ee = np.zeros((8, 3))
    ee[3, 2] = 0.02
    demo2 = dict(action=act.copy(), ee_pos=ee.copy())
    demo2["ee_pos"][3, 2] = 0.09  # z[1]: the TCP when episode 2's command came
    demo2["action"][3, 9] = 0.09
    success = np.zeros((t_len, b), bool)
    success[-1, 2] = True
    height = lambda q: np.asarray(q)[:, 0]  # noqa: E731
    demos = [dict(action=act, ee_pos=ee)] * 2 + [demo2]
    out = clc.close_heights(grip, z, plan, k, height, demos, success)
    assert out["closes"] == 2 and out["successful"]["closes"] == 1
    f = out["failed"]
    assert f["closes"] == 1 and np.allclose(f["tcp_above_demo_mm"], 30)
    assert np.allclose(f["target_above_demo_mm"], 10) and np.allclose(f["demo_target_above_mm"], 5)
    assert np.allclose(f["descent_mm_per_step"], 10)
    s = out["successful"]
    assert np.allclose(s["tcp_above_demo_mm"], 0) and np.allclose(s["target_above_demo_mm"], 0)
    assert s["descent_mm_per_step"] is None  # closed at step 2: no 3 steps before it
    assert np.allclose(out["tcp_above_demo_mm"], [7.5, 15, 22.5])  # quartiles of 0 and 30
    json.dumps(out)  # float32 heights come out as plain floats
    first, second = out["per_close_mm"]
    assert first == [30.0, 10.0, 10.0] and second[:2] == [0.0, 0.0] and np.isnan(second[2])
    opening = np.full((t_len, b), 0.001)
    opening[:, 2] = 0.05  # episode 2's fingers stop on the object: a grasp
    rows = clc.close_heights(grip, z, plan, k, height, demos, success, opening)["per_close_mm"]
    assert [r[3] for r in rows] == [0, 1]


def test_tcp_height_and_demo_hold_opening():
    """The FK height function against MuJoCo C at the home pose; a demo's hold opening is the
    median opening once its close has settled."""
    import mujoco
    from posa_jax.sim import assets
    m = assets.load_model()
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    ids = assets.model_ids(m)
    h = clc.tcp_height_fn(len(ids.obj_body))(d.qpos[ids.arm_qpos][None])
    np.testing.assert_allclose(h, [d.site_xpos[ids.tcp_site][2]], atol=1e-9)
    act = np.zeros((20, 17))
    act[8:, -1] = 1
    state = np.zeros((20, 17))
    state[:, 7] = np.r_[np.full(10, 0.08), np.full(10, 0.05)]
    state[15, 7] = 0.051
    assert clc.demo_hold_opening({"action": act, "state": state}) == 0.05
    assert clc.demo_hold_opening({"action": act * 0, "state": state}) is None


def test_close_nearest_closed_form():
    """Footprints of the bread (slot 0, half 7.5 x 3.4 cm) at the origin along x and of the
    water bottle (round, half 2.7 cm) at (0.3, 0), both placed; a parked slot at (0, -0.3).
    Episode 0 closes at step 2 over the bread's end (6 cm along its long axis: inside its
    footprint), episode 1 at step 1 1 cm outside the bottle's, episode 2 over the parked slot
    (near neither), episode 3 never closes, episode 4 only after it ended."""
    import types
    from posa_jax.sim import objects
    t_len, b = 4, 5
    grip = np.zeros((t_len, b))
    grip[2:, 0] = grip[1:, 1] = grip[3:, 2] = grip[3:, 4] = 1
    ee = np.zeros((t_len, b, 3))
    ee[2, 0, :2] = [0.06, 0.0]
    ee[1, 1, :2] = [0.3, 0.037]
    ee[3, 2, :2] = [0.0, -0.3]
    ids = [objects.index_of("bread"), objects.index_of("water_bottle"), 0]
    scenes = types.SimpleNamespace(
        obj_id=np.tile(ids, (b, 1)), yaw=np.zeros((b, 3)), active=np.tile([True, True, False],
                                                                          (b, 1)),
        pos=np.tile(np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.0, -0.3, 0.0]]), (b, 1, 1)))
    ended = np.array([4, 4, 4, 4, 3])
    out = clc.close_nearest(grip, ee, scenes, ended)
    assert out == dict(closes=3, target=1, distractor=1, neither=1)
    assert clc.close_nearest(grip, ee, scenes, ended, reach=0.005)["distractor"] == 0
    scenes.yaw[:, 0] = np.pi / 2   # the bread turned across: its side is now 2.6 cm away
    assert clc.close_nearest(grip, ee, scenes, ended)["target"] == 0
    assert clc.close_nearest(grip, ee, scenes, ended, reach=0.03)["target"] == 1


def test_demo_scenes_are_rebuilt_from_metadata():
    """``demo_trials`` rebuilds each demo's scene and env key from its metadata as the
    generator built them (``generate.demo_scenes``), conditions mixed and the episodes' order
    kept; another seed gives another scene. Changed (another condition, redrawn distractors),
    the target keeps the demo's pose. ``expert_first_chunks`` reruns the expert there."""
    from posa_jax.data import generate
    from posa_jax.sim import objects, scene as scene_lib
    from posa_jax.sim.defaults import sim_config
    from posa_jax.sim.env import GraspEnv
    cfg = sim_config()
    cfg.render = False
    env = GraspEnv(cfg)
    metas = [dict(object="carrot", condition="basic", seed=7, grid_cell=12),
             dict(object="bread", condition="unseen_lighting", seed=9, grid_cell=3),
             dict(object="bread", condition="basic", seed=8, grid_cell=0)]
    scenes, keys, names = clc.demo_trials(env, [dict(episode_metadata=m) for m in metas])
    assert names == ["carrot", "bread", "bread"]
    for b, m in enumerate(metas):
        prior = scene_lib.make_prior(m["condition"], num_slots=int(cfg.num_slots),
                                     disk_radius=float(cfg.disk_radius))
        want, want_keys, _ = generate.demo_scenes(
            prior, jnp.asarray([m["seed"]]), jnp.asarray([objects.index_of(m["object"])]),
            jnp.asarray([m["grid_cell"]]))
        for got_leaf, want_leaf in zip(jax.tree.leaves(scenes), jax.tree.leaves(want)):
            np.testing.assert_allclose(np.asarray(got_leaf)[b], np.asarray(want_leaf)[0],
                                       rtol=0, atol=1e-6)  # jit vs eager rounding
        np.testing.assert_array_equal(np.asarray(keys)[b], np.asarray(want_keys)[0])
    other, _, _ = clc.demo_trials(env, [dict(episode_metadata=dict(metas[0], seed=70))])
    assert not np.allclose(np.asarray(other.pos)[0], np.asarray(scenes.pos)[0])

    # changed demo scenes: the target stays where the demo had it, the env keys are the demo's
    demos = [dict(episode_metadata=m) for m in metas]
    get = lambda sc, name: np.asarray(getattr(sc, name))  # noqa: E731
    redrawn, r_keys, _ = clc.demo_trials(env, demos, new_distractors=1)
    np.testing.assert_array_equal(np.asarray(r_keys), np.asarray(keys))
    for name in ("cell", "condition", "table_rgb", "table_pattern", "light_dir", "ambient",
                 "obj_rgb_jitter"):
        np.testing.assert_allclose(get(redrawn, name), get(scenes, name), atol=1e-6)
    for name in ("pos", "yaw", "obj_id"):
        np.testing.assert_allclose(get(redrawn, name)[:, 0], get(scenes, name)[:, 0], atol=1e-6)
    moved = np.abs(get(redrawn, "pos")[:, 1:] - get(scenes, "pos")[:, 1:]).max(-1)  # [3, S-1]
    assert (moved > 0.01).mean() > 0.5        # most distractors went elsewhere
    again = clc.demo_trials(env, demos, new_distractors=2)[0]
    assert not np.allclose(get(again, "pos")[:, 1:], get(redrawn, "pos")[:, 1:])
    bg = clc.demo_trials(env, demos, condition="unseen_background")[0]
    np.testing.assert_allclose(get(bg, "pos"), get(scenes, "pos"), atol=1e-6)
    np.testing.assert_allclose(get(bg, "light_dir")[[0, 2]], get(scenes, "light_dir")[[0, 2]],
                               atol=1e-6)
    assert (get(bg, "table_pattern") != get(scenes, "table_pattern")).all()  # held-out looks
    assert (get(bg, "condition") == scene_lib.CONDITIONS.index("unseen_background")).all()
    with pytest.raises(ValueError, match="unknown condition 'foggy'; valid: basic"):
        clc.demo_trials(env, demos, condition="foggy")
    with pytest.raises(ValueError, match="new_distractors=0: give k >= 1"):
        clc.demo_trials(env, demos, new_distractors=0)

    # the expert rerun from each demo's own start state with other keys (start_chunk's floor)
    start = jax.jit(jax.vmap(env.reset))(keys, scenes)   # eager: 3x longer
    state = np.asarray(jax.vmap(lambda s: env.proprio(s.data)[0])(start))
    eps = [dict(episode_metadata=m, state=state[b][None]) for b, m in enumerate(metas)]
    # 3 envs, 130 steps, no rendering: the rollout tests/test_sim_physics.py compiles (one
    # compile in the session's persistent cache serves both)
    chunks = diagnose.expert_first_chunks(env, eps, draws=2, steps=130)
    assert chunks.shape == (2, 3, 130, 7) and np.isfinite(chunks).all()
    assert np.abs(chunks[:, :, 0]).max() < 0.3   # relative to the start state (absolute: ~2)
    assert not np.allclose(chunks[0], chunks[1])   # other expert keys, other draws
