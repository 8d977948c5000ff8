"""Long-horizon and spatial tasks: specs, instructions, layouts, stage table, multi-event anchors,
and one scripted box_long rollout (one MJX compile, shared through a module fixture)."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from posa_jax import anchors, task_eval
from posa_jax.data import windows
from posa_jax.sim import assets, defaults, expert_multi, objects, task_trials, tasks
from posa_jax.sim.task_env import TaskEnv


# ----------------------------------------------------------------------------- specs
def test_instructions_and_held_out_split():
    box = tasks.get_task("box_long")
    assert tasks.instruction(box, ("bread", "", "")) == "open the box and put the bread in it"
    side = tasks.get_task("place_side")
    assert tasks.instruction(side, ("bread", "left", "")) == "put the bread on the left"
    carrot = tasks.get_task("carrot_plate")
    assert (tasks.instruction(carrot, ("carrot", "right", "upper"))
            == "grasp the upper end of the carrot and place it right of the plate")
    for spec in tasks.TASKS.values():
        train, held = tasks.combos(spec, "train"), tasks.combos(spec, "eval")
        assert held and train and not set(train) & set(held)
        assert sorted(train + held) == sorted(tasks.combos(spec, "all"))
        assert tasks.make_prior(spec.name).combos == tuple(train)  # default: training combos


def test_instruction_naming_absent_object_raises():
    with pytest.raises(ValueError, match="'mug'.*not in the 'place_side' scene"):
        tasks.make_prior("place_side", combos_=[("mug", "left", "")])
    with pytest.raises(ValueError, match="not among"):
        tasks.make_prior("place_side", combos_=[("bread", "below", "")])
    with pytest.raises(ValueError, match="unknown task"):
        tasks.make_prior("stack_cups")
    with pytest.raises(ValueError, match="needs 3 object slots"):
        tasks.make_prior("box_long", num_slots=2)


def test_sides_follow_the_head_camera():
    """'right' projects right of the image centre, 'top' above it (camera from the MJCF)."""
    m = assets.load_model()
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    cam = int(assets.model_ids(m).cam[0])
    h = w = 96
    f = 0.5 * h / np.tan(0.5 * np.deg2rad(m.cam_fovy[cam]))
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]], np.float32)
    pose = np.eye(4, dtype=np.float32)
    pose[:3, :3] = d.cam_xmat[cam].reshape(3, 3) * np.array([1.0, -1.0, -1.0])
    pose[:3, 3] = d.cam_xpos[cam]
    c = np.asarray(tasks.SCENE_CENTER + (0.0,), np.float32)
    dirs = tasks.head_directions()
    pts = [c] + [c + 0.15 * np.r_[dirs[s], 0.0] for s in ("right", "left", "top")]
    uv, _, valid = anchors.project_points(np.stack(pts), K, pose, (h, w))
    uv = np.asarray(uv)
    assert np.all(valid)
    assert uv[1, 0] > uv[0, 0] + 5 and uv[2, 0] < uv[0, 0] - 5 and uv[3, 1] < uv[0, 1] - 5
    for s, (x, y) in tasks.SIDE_POINTS.items():  # side points lie on their side
        score = np.dot(np.array([x, y]) - np.asarray(tasks.SCENE_CENTER), dirs[s])
        assert score > tasks.SIDE_MARGIN[s] + 0.01


@pytest.mark.parametrize("task", list(tasks.TASKS))
def test_sampled_layouts(task):
    prior = tasks.make_prior(task, split="all")
    n = 2 * len(prior.combos)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(n))
    combo = jnp.arange(n) % len(prior.combos)
    sc, goal = jax.jit(jax.vmap(lambda k, c: tasks.sample(k, prior, c)))(keys, combo)
    spec = tasks.get_task(task)
    ids = np.asarray(sc.obj_id)
    n_active = 1 + len(spec.props)
    assert np.all(np.asarray(sc.active)[:, :n_active]) and not np.any(
        np.asarray(sc.active)[:, n_active:])
    for k, p in enumerate(spec.props, start=1):
        assert np.all(ids[:, k] == objects.index_of(p))
    want = [objects.index_of(prior.combos[int(c)][0]) for c in combo]
    assert np.array_equal(ids[:, 0], want)
    pos = np.asarray(sc.pos)
    if task == "box_long":  # the lid sits on the box
        np.testing.assert_allclose(pos[:, 2, :2], pos[:, 1, :2])
        assert np.all(pos[:, 2, 2] > 0.06)
    if task == "carrot_plate":  # the grasp offset points at the named end
        top = tasks.head_directions()["top"]
        yaw = np.asarray(sc.yaw)[:, 0]
        axis = np.stack([np.cos(yaw), np.sin(yaw)], -1)
        toward = np.asarray(goal.end_sign) * (axis @ top)
        upper = np.asarray(goal.end) == tasks.ENDS.index("upper")
        assert np.all(np.where(upper, toward, -toward) > 0.5)


# ----------------------------------------------------------------------------- anchors
def test_multi_event_anchor_switch_points():
    """close, open, close, open: each frame's task anchor is the next event's ee position."""
    closed = np.array([0, 0, 1, 1, 1, 0, 0, 0, 1, 1, 0, 0], bool)
    events = [2, 5, 8, 10]
    T = closed.size
    ee = np.stack([np.arange(T), 10.0 + np.arange(T), np.zeros(T)], -1).astype(np.float32)
    want_idx = np.array([2, 2, 2, 5, 5, 5, 8, 8, 8, 10, 10, -1])
    pts, valid = anchors.next_event_points(ee, closed)
    np.testing.assert_array_equal(np.asarray(valid), want_idx >= 0)
    np.testing.assert_allclose(np.asarray(pts)[:-1], ee[want_idx[:-1]])
    assert np.array_equal(np.flatnonzero(np.asarray(anchors.gripper_events(closed))), events)
    # the data loader's path: prepare_episode -> window_at
    np.testing.assert_array_equal(windows.next_event_index(closed), want_idx)
    ep = dict(head_image=np.zeros((T, 4, 4, 3), np.uint8), wrist_image=np.zeros((T, 4, 4, 3),
              np.uint8), state=np.zeros((T, 17), np.float32),
              action=np.zeros((T, 17), np.float32), ee_pos=ee, gripper_closed=closed,
              cam_K=np.zeros((T, 2, 3, 3), np.float32),
              cam_pose=np.zeros((T, 2, 4, 4), np.float32), language_instruction="x")
    stats = {k: dict(mean=np.zeros(17, np.float32), std=np.ones(17, np.float32),
                     q01=-np.ones(17, np.float32), q99=np.ones(17, np.float32))
             for k in ("state", "action")}
    prep = windows.prepare_episode(ep, stats, lambda texts: np.zeros((len(texts), 4), np.int32))
    for t in range(T):
        w = windows.window_at(prep, t, chunk=4)
        assert bool(w["task_valid"]) == (want_idx[t] >= 0)
        if want_idx[t] >= 0:
            np.testing.assert_allclose(w["task_point"], ee[want_idx[t]])


# ----------------------------------------------------------------------------- tables
def test_stage_table_from_fake_traj():
    T, B = 5, 4
    stage = np.zeros((T, B, 3), bool)
    stage[2:, 0] = True          # all three stages
    stage[1:, 1, :2] = True      # open + pick only
    stage[3:, 2, 0] = True       # open only
    traj = dict(stage=stage, success=stage[..., -1], failed=np.zeros((T, B), bool))
    m = task_eval.stage_metrics(traj)
    cell = task_eval.summarize(tasks.get_task("box_long"), m,
                               [("bread", "", "")] * 3 + [("carrot", "", "")])
    assert cell["stages"]["open_put_down"]["successes"] == 3
    assert cell["stages"]["pick_up"]["successes"] == 2
    assert cell["overall"]["rate"] == 0.25 and cell["steps_to_success"] == 3.0
    md = task_eval.stage_table({"expert": {"box_long": cell}})
    assert "| Method | Open&Put down | Pick up | Put in | Overall | n |" in md
    assert "| expert | 75.0 | 50.0 | 25.0 | 25.0 | 4 |" in md


# ----------------------------------------------------------------------------- rollout
@pytest.fixture(scope="module")
def box_rollout():
    cfg = defaults.sim_config()
    cfg.render, cfg.num_slots = False, 3  # the object, the box and its lid: no parked slots
    env = TaskEnv(cfg, "box_long")
    trials = task_trials.make_trials(env, 2, split="all")
    fn = jax.jit(task_trials.expert_rollout(env, int(env.cfg.episode_length)))
    traj = jax.device_get(fn(*trials.args))
    return env, trials, traj


def test_box_long_expert_stages_and_events(box_rollout):
    env, trials, traj = box_rollout
    m = task_eval.stage_metrics(traj)
    assert m["success"].all(), f"failed: {np.asarray(trials.instructions)[~m['success']]}"
    order = m["stage_step"]
    assert np.all(np.diff(order, axis=1) > 0), order  # open, then pick, then put in
    # two pick-and-place segments -> close, open, close, open in the commanded gripper
    grip = np.asarray(traj["action"])[..., 16] > 0.5
    for b in range(grip.shape[1]):
        t_end = int(np.argmax(np.asarray(traj["success"])[:, b]))
        ev = np.flatnonzero(np.asarray(anchors.gripper_events(grip[:t_end + 1, b])))
        assert len(ev) == 4, ev
    final = np.asarray(traj["obj_pos"])[-1]
    assert np.all(np.linalg.norm(final[:, 2, :2] - final[:, 1, :2], axis=-1) > 0.12)
    assert not np.asarray(traj["failed"]).any()
    assert expert_multi.PHASES[int(np.asarray(traj["phase"])[0, 0])] in ("approach", "align")
