"""Scripted expert success on basic scenes, scene sampling protocol and input validation."""

import posa_jax  # noqa: F401  (XLA CPU flag before jax)

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from posa_jax.sim import env as env_lib, expert as expert_lib, objects, scene as sc

NUM_SCENES = 12  # every training object twice


@pytest.fixture(scope="module")
def basic_rollout(env):
    prior = sc.make_prior("basic")
    seeds = jnp.arange(100, 100 + NUM_SCENES)
    keys = jax.vmap(sc.seed_key)(seeds)
    # every training object at least twice, cells spread over the grid
    targets = jnp.asarray([i % len(objects.TRAIN_NAMES) for i in range(NUM_SCENES)])
    cells = jnp.asarray([(7 * i) % sc.NUM_CELLS for i in range(NUM_SCENES)])
    scenes = jax.device_put(jax.vmap(lambda k, t, c: sc.sample(k, prior, t, c))(
        keys, targets, cells))
    roll = jax.jit(expert_lib.make_rollout(env, expert_lib.Expert(env),
                                           int(env.cfg.episode_length), with_obs=False))
    k1 = jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys)
    k2 = jax.vmap(lambda k: jax.random.fold_in(k, 2))(keys)
    st, traj = roll(k1, k2, scenes)
    return scenes, st, jax.tree_util.tree_map(np.asarray, traj)


@pytest.mark.slow
def test_expert_succeeds_on_basic_scenes(basic_rollout):
    scenes, st, traj = basic_rollout
    success = np.asarray(st.success)
    rate = success.mean()
    print(f"expert success on {NUM_SCENES} basic scenes: {rate:.3f}; objects of failures: "
          f"{[objects.NAMES[int(i)] for i in np.asarray(scenes.obj_id[:, 0])[~success]]}")
    assert rate >= 0.9
    assert not np.asarray(st.failed).any()
    assert not np.asarray(st.knocked)[success].any()


@pytest.mark.slow
def test_expert_actions_are_teleop_like(basic_rollout):
    """Gripper opens then closes once; commanded ee moves smoothly; joint part is finite."""
    _, st, traj = basic_rollout
    act = traj["action"]                                # [T, B, 17]
    done = traj["done"]
    live = ~done
    assert np.isfinite(act[live]).all()
    g = act[..., 16]
    for b in range(act.shape[1]):
        gb = g[live[:, b], b]
        assert gb[0] == 0.0 and gb[-1] == 1.0 and np.count_nonzero(np.diff(gb)) == 1
    step = np.linalg.norm(np.diff(act[..., :3], axis=0), axis=-1)[live[1:]]
    assert step.max() < 0.03          # < 3 cm per 50 ms control step
    r6 = act[..., 3:9][live]
    rot = np.asarray(env_lib.rot_from_6d(jnp.asarray(r6)))
    np.testing.assert_allclose(rot[:, 2, 2], -1.0, atol=1e-4)  # top-down


def test_scene_sampling_protocol():
    prior = sc.make_prior("basic")
    keys = jax.vmap(sc.seed_key)(jnp.arange(64))
    cells = jnp.arange(64) % sc.NUM_CELLS
    sampler = jax.vmap(lambda k, c: sc.sample(k, prior, None, c))  # eager beats a compile here
    scenes = sampler(keys, cells)
    pos, act, oid = (np.asarray(x) for x in (scenes.pos, scenes.active, scenes.obj_id))
    centers = sc.GRID_CENTERS[np.asarray(cells)]
    assert (np.linalg.norm(pos[:, 0, :2] - centers, axis=-1) <= prior.disk_radius + 1e-6).all()
    assert act[:, 0].all() and act.mean() > 0.98
    assert set(oid[:, 0].tolist()) <= set(prior.targets)
    assert (oid[:, 1:] != oid[:, :1]).all()      # distractors are other objects
    cat = objects.catalog_arrays()
    g = np.stack(np.meshgrid(np.linspace(-1, 1, 9), np.linspace(-1, 1, 9)), -1).reshape(-1, 2)

    def assert_apart(scenes):  # no active object's footprint reaches into another's
        pos, yaw, oid = (np.asarray(x) for x in (scenes.pos, scenes.yaw, scenes.obj_id))

        def rect_points(b, i):      # points filling object i's footprint rectangle, world xy
            c, s_ = np.cos(yaw[b, i]), np.sin(yaw[b, i])
            rot = np.array([[c, -s_], [s_, c]])
            local = cat["foot_center"][oid[b, i]] + g * cat["foot_half"][oid[b, i]]
            return pos[b, i, :2] + local @ rot.T

        def inside(p, b, j):        # strictly inside object j's footprint rectangle
            c, s_ = np.cos(yaw[b, j]), np.sin(yaw[b, j])
            local = ((p - pos[b, j, :2]) @ np.array([[c, -s_], [s_, c]])
                     - cat["foot_center"][oid[b, j]])
            return (np.abs(local) < cat["foot_half"][oid[b, j]] - 1e-6).all(-1)

        for b in range(len(pos)):
            idx = np.nonzero(np.asarray(scenes.active)[b])[0]
            for i in idx:
                for j in idx:
                    if i != j:
                        assert not inside(rect_points(b, i), b, j).any(), (b, i, j)

    assert_apart(scenes)
    # distractor_rng: other distractors around the same target, in the same appearance
    redraw = jax.vmap(lambda k, c: sc.sample(k, prior, None, c, jax.random.fold_in(k, 9)))(
        keys[:16], cells[:16])
    assert_apart(redraw)
    for name in ("pos", "yaw", "obj_id", "active"):
        np.testing.assert_array_equal(np.asarray(getattr(redraw, name))[:, 0],
                                      np.asarray(getattr(scenes, name))[:16, 0])
    for name in ("cell", "obj_rgb_jitter", "table_rgb", "light_dir", "light_intensity"):
        np.testing.assert_array_equal(np.asarray(getattr(redraw, name)),
                                      np.asarray(getattr(scenes, name))[:16])
    assert (np.abs(np.asarray(redraw.pos)[:, 1:] - pos[:16, 1:]).max(-1) > 0.01).mean() > 0.5
    assert (np.asarray(redraw.obj_id)[:, 1:] != np.asarray(redraw.obj_id)[:, :1]).all()
    # same seed, same scene; different seeds, different placements
    again = sampler(keys, cells)
    np.testing.assert_array_equal(np.asarray(again.pos), pos)
    assert len({tuple(np.round(p[0], 5)) for p in pos}) == len(pos)
    # conditions move appearance out of the training range
    def batch(prior):  # eager vmap: cheaper than compiling the sampler once per prior
        return jax.vmap(lambda k: sc.sample(k, prior))(keys[:32])

    base = batch(prior)
    bg = batch(sc.make_prior("unseen_background"))
    li = batch(sc.make_prior("unseen_lighting"))
    assert set(np.asarray(bg.table_pattern).tolist()).isdisjoint(
        np.asarray(base.table_pattern).tolist())
    assert np.asarray(li.light_dir[:, 2]).max() > np.asarray(base.light_dir[:, 2]).max()
    many = batch(sc.make_prior("distractors", num_slots=7))
    assert np.asarray(many.active).sum(1).mean() > 6.7
    novel = {objects.index_of(n) for n in objects.UNSEEN_NAMES}
    assert novel & set(np.asarray(many.obj_id[:, 1:]).ravel().tolist())
    un = batch(sc.make_prior("unseen_objects"))
    assert set(np.asarray(un.obj_id[:, 0]).tolist()) <= {objects.index_of(n)
                                                          for n in objects.UNSEEN_NAMES}


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="basic"):
        sc.make_prior("sunny")
    with pytest.raises(ValueError, match=r"\[0, 0.04\]"):
        sc.make_prior("basic", disk_radius=0.2)
    with pytest.raises(ValueError, match="num_slots"):
        sc.make_prior("distractors", num_slots=5, num_distractors=6)  # needs 7 slots
    assert sc.make_prior("distractors", num_slots=5).num_distractors == 4
    assert sc.make_prior("distractors", num_slots=7).num_distractors == 6
    with pytest.raises(ValueError, match="bread"):
        sc.make_prior("basic", targets=("pizza",))
    with pytest.raises(ValueError, match="train seeds"):
        sc.check_seeds([sc.EVAL_SEEDS[0]], "train")
    with pytest.raises(ValueError, match="eval seeds"):
        sc.check_seeds([3], "eval")
    assert sc.TRAIN_SEEDS[1] <= sc.EVAL_SEEDS[0]
    assert objects.instruction("chocolate_bag") == "pick up the chocolate bag"
    tasks = sc.protocol(["bread"])
    assert len(tasks) == 200 and {t[1] for t in tasks} == set(range(25))


def test_tcp_yaw_inverts_topdown_rot_and_yaw_gap_folds():
    """Closed form: the yaw read back from the expert's own top-down rotation, and the gap of
    a parallel-jaw grasp folded by pi."""
    yaws = jnp.asarray([-3.0, -1.2, 0.0, 0.4, 2.9])
    R = jax.vmap(expert_lib.topdown_rot)(yaws)
    np.testing.assert_allclose(expert_lib.tcp_yaw(R), yaws, atol=1e-6)
    gap = jax.vmap(expert_lib.yaw_gap)(jnp.asarray([0.1, np.pi + 0.1, 1.5, -1.5]),
                                       jnp.zeros(4))
    np.testing.assert_allclose(gap, [0.1, 0.1, 1.5, 1.5], atol=1e-6)


@pytest.mark.slow
def test_dart_yaw_noise_perturbs_the_hand_not_the_labels(env):
    """``Expert(yaw_noise=...)``: the executed hand yaw wanders off the commanded one before
    the close (by more than 10 degrees somewhere), the recorded commanded yaw stays as smooth
    as the expert's rate limit, and the expert still grasps."""
    from posa_jax import actions as actions_lib
    prior = sc.make_prior("basic")
    seeds = jnp.arange(300, 304)
    keys = jax.vmap(sc.seed_key)(seeds)
    targets = jnp.asarray([objects.index_of(n) for n in ("bread", "carrot") * 2])
    cells = jnp.asarray([(5 * i) % sc.NUM_CELLS for i in range(4)])
    scenes = jax.vmap(lambda k, t, c: sc.sample(k, prior, t, c))(keys, targets, cells)
    roll = jax.jit(expert_lib.make_rollout(env, expert_lib.Expert(env, yaw_noise=0.35),
                                           int(env.cfg.episode_length), with_obs=False))
    k1 = jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys)
    k2 = jax.vmap(lambda k: jax.random.fold_in(k, 2))(keys)
    st, traj = roll(k1, k2, scenes)
    traj = jax.tree_util.tree_map(np.asarray, traj)
    commanded = actions_lib.yaw_of_rot6d(traj["action"][..., 3:9].astype(np.float64))
    hand = actions_lib.yaw_of_rot6d(traj["state"][..., 11:17].astype(np.float64))
    before_close = (traj["action"][..., 16] < 0.5) & ~traj["done"]
    gap = np.abs(actions_lib.wrap_angle(2 * (commanded - hand))) / 2
    assert np.degrees(gap[before_close].max()) > 10.0
    from posa_jax.sim.assets import TIMESTEP
    dt = float(env.cfg.substeps) * TIMESTEP
    step = np.abs(actions_lib.wrap_angle(2 * np.diff(commanded, axis=0))) / 2
    assert step[~traj["done"][1:]].max() <= 1.5 * dt + 1e-4
    assert np.asarray(st.success).mean() >= 0.75
