"""MJX vs MuJoCo C on our MJCF, contact filtering, divergence / NaN handling (real physics)."""

import posa_jax  # noqa: F401  (XLA CPU flag before jax)

import copy

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from posa_jax.sim import assets, expert as expert_lib, scene as sc

pytestmark = pytest.mark.slow
STEPS = 200


@pytest.fixture(scope="module")
def grasp_rollout(env):
    """One expert episode in MJX (seed 0, a bread target) with its recorded actions."""
    prior = sc.make_prior("basic")
    key = sc.seed_key(0)
    scene = sc.sample(key, prior, target=1, cell=12)
    # batch of 3 copies: the held-grasp test then shares its compiled step with the NaN test
    scenes = jax.device_put(jax.tree_util.tree_map(lambda x: jnp.stack([x] * 3), scene))
    roll = jax.jit(expert_lib.make_rollout(env, expert_lib.Expert(env), 130, with_obs=False))
    keys = jnp.stack([jax.random.fold_in(key, 1)] * 3)
    st, traj = roll(keys, jnp.stack([jax.random.fold_in(key, 2)] * 3), scenes)
    return scene, st, jax.tree_util.tree_map(np.asarray, traj)


@pytest.fixture(scope="module")
def step3(env):
    return jax.jit(jax.vmap(env.step))


def test_model_names_and_contact_filter():
    m = assets.load_model()
    ids = assets.model_ids(m)
    assert m.nmat >= 1 and len(ids.cam) == 2
    assert [m.camera(int(c)).name for c in ids.cam] == ["head", "wrist"]
    colliding = {m.geom(g).name for g in range(m.ngeom)
                 if m.geom_contype[g] or m.geom_conaffinity[g]}
    expected = {"table", "left_pad", "left_pad2", "right_pad", "right_pad2"} | {
        f"obj{k}_{p}" for k in range(len(ids.obj_body)) for p in ("box", "cap")}
    assert colliding == expected
    # no MJX-unsupported pairs among colliding geoms
    types = {m.geom(g).name: m.geom_type[g] for g in range(m.ngeom)}
    bad = {mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_ELLIPSOID}
    assert not any(types[n] in bad for n in colliding)
    # pads touch the table and objects, objects touch the table; pads never touch each other
    bit = lambda a, b: bool(m.geom_contype[a] & m.geom_conaffinity[b]  # noqa: E731
                            or m.geom_contype[b] & m.geom_conaffinity[a])
    g = {n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)
         for n in ("table", "left_pad", "right_pad", "obj0_box", "obj1_cap")}
    assert bit(g["left_pad"], g["table"]) and bit(g["obj0_box"], g["table"])
    assert bit(g["left_pad"], g["obj0_box"]) and not bit(g["left_pad"], g["right_pad"])
    assert not bit(g["obj0_box"], g["obj1_cap"])
    # candidate pairs MJX sees: object geoms x (table + pads), pads x table
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    for i in range(d.ncon):
        names = {m.geom(d.contact[i].geom1).name, m.geom(d.contact[i].geom2).name}
        assert names & {"table", "left_pad", "left_pad2", "right_pad", "right_pad2"}


def _tcp_target_qpos(m, d, target, iters: int = 200):
    """Arm joints [7] that put the TCP at ``target`` [3] with the home orientation, by damped
    least squares on the kinematics alone (no contacts: the table does not stop it here)."""
    ids = assets.model_ids(m)
    s = mujoco.MjData(m)
    s.qpos[:] = d.qpos
    mujoco.mj_kinematics(m, s)
    r0 = s.site_xmat[ids.tcp_site].reshape(3, 3).copy()
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for _ in range(iters):
        mujoco.mj_kinematics(m, s)
        mujoco.mj_comPos(m, s)
        mujoco.mj_jacSite(m, s, jp, jr, ids.tcp_site)
        r = s.site_xmat[ids.tcp_site].reshape(3, 3)
        err = np.concatenate([target - s.site_xpos[ids.tcp_site],
                              0.5 * np.cross(r.T, r0.T).sum(0)])
        jac = np.concatenate([jp[:, ids.arm_dof], jr[:, ids.arm_dof]])
        s.qpos[ids.arm_qpos] += jac.T @ np.linalg.solve(jac @ jac.T + 1e-4 * np.eye(6), err)
    mujoco.mj_kinematics(m, s)
    return s.qpos[ids.arm_qpos].copy(), s.site_xpos[ids.tcp_site].copy()


def test_pads_stop_the_hand_at_the_table():
    """Joint targets ramped over 1 s (TCP about 0.3 m/s, a fast policy's pace) toward a pose
    that would bury the TCP 6 cm in the table: the pads (7 mm spheres at the TCP's height)
    land on the table and the TCP stays above it, in MuJoCo C."""
    m = assets.load_model()
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    ids = assets.model_ids(m)
    q0 = d.qpos[ids.arm_qpos].copy()
    q, reached = _tcp_target_qpos(m, d, np.array([0.45, 0.0, -0.06]))
    assert reached[2] < -0.05, reached  # the kinematic target is well below the table top
    n, low = int(1.0 / m.opt.timestep), np.inf
    for i in range(n + 200):
        d.ctrl[:7] = q0 + min(1.0, i / n) * (q - q0)
        mujoco.mj_step(m, d)
        low = min(low, d.site_xpos[ids.tcp_site][2])
    assert np.all(np.isfinite(d.qpos))
    assert low > 0.002, low  # without pad-table contacts it would reach -6 cm
    assert abs(d.site_xpos[ids.tcp_site][:2] - reached[:2]).max() < 0.05


def test_mjx_matches_mujoco_without_contacts():
    """200 steps from one state under the same controls: arm joints agree within 1e-3 rad."""
    m = copy.copy(assets.load_model())
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    t = np.arange(STEPS, dtype=np.float64) * m.opt.timestep
    home = np.asarray(assets.HOME_QPOS)
    ctrl = np.tile(d.ctrl, (STEPS, 1))
    ctrl[:, :7] = home + 0.4 * np.sin(2 * np.pi * 0.8 * t[:, None] + np.arange(7))
    ctrl[:, 7:] = assets.FINGER_MAX * (0.5 + 0.5 * np.cos(2 * np.pi * t))[:, None]
    mx = mjx.put_model(m)
    dx = mjx.put_data(m, d)

    @jax.jit
    def run(dx, ctrl):
        def body(d, u):
            d = mjx.step(mx, d.replace(ctrl=u))
            return d, d.qpos
        return jax.lax.scan(body, dx, ctrl)[1]

    q_mjx = np.asarray(run(dx, jnp.asarray(ctrl, jnp.float32)))
    q_c = np.zeros_like(q_mjx)
    for k in range(STEPS):
        d.ctrl[:] = ctrl[k]
        mujoco.mj_step(m, d)
        q_c[k] = d.qpos
    arm = np.r_[np.arange(7), 7, 8]
    moved = np.abs(q_c[-1, :7] - home).max()
    assert moved > 0.05, "the controls should move the arm"
    np.testing.assert_allclose(q_mjx[:, arm], q_c[:, arm], atol=1e-3)


def test_grasp_holds_in_mjx_and_mujoco(env, grasp_rollout, step3):
    """The MJX expert lifts the bread; replaying its joint/gripper commands open loop in
    MuJoCo C from the same initial state lifts it too, and both hold it >= 5 cm up."""
    scene, st, traj = grasp_rollout
    rest = float(env.cat["rest_z"][int(scene.obj_id[0])])
    z_mjx = traj["obj_pos"][:, 0, 0, 2] - rest
    assert bool(st.success[0]) and z_mjx.max() >= 0.05
    # MJX: keep holding 2 s more (the episode froze at success; un-freeze it)
    step = step3
    held = st.replace(done=jnp.zeros_like(st.done), success=jnp.zeros_like(st.success))
    last_action = jnp.asarray(traj["action"][-1])
    for _ in range(40):
        held = step(held, last_action)
    z_held = float(held.data.xpos[0, env.ids.obj_body[0], 2]) - rest
    assert z_held >= 0.05 and not bool(held.failed[0]), f"MJX dropped the target ({z_held:.3f})"
    mjm = env.mj_model_for(scene)
    d = mujoco.MjData(mjm)
    st0 = env.reset(jax.random.fold_in(sc.seed_key(0), 1), scene)
    d.qpos[:] = np.asarray(st0.data.qpos)
    d.ctrl[:] = np.asarray(st0.data.ctrl)
    mujoco.mj_forward(mjm, d)
    body = int(env.ids.obj_body[0])
    z_c = []
    actions = traj["action"][:, 0]
    last = int(np.nonzero(traj["done"][:, 0])[0][0]) if traj["done"][:, 0].any() else len(actions)
    hold = np.repeat(actions[last - 1:last], 40, axis=0)  # keep holding after success
    lo, hi = np.asarray(assets.ARM_RANGE).T
    for a in np.concatenate([actions[:last], hold]):   # env.ctrl_from_action, in numpy
        finger = assets.FINGER_MAX * (1.0 - np.clip(a[16], 0.0, 1.0))
        d.ctrl[:] = np.r_[np.clip(a[9:16], lo, hi), finger, finger]
        for _ in range(env.substeps):
            mujoco.mj_step(mjm, d)
        z_c.append(d.xpos[body, 2] - rest)
    z_c = np.asarray(z_c)
    assert z_c.max() >= 0.05, f"MuJoCo C did not lift the target (max {z_c.max():.3f} m)"
    assert z_c[-20:].min() >= 0.05, "MuJoCo C dropped the target while holding"
    moved = np.linalg.norm(d.xpos[env.ids.obj_body[1:], :2] - np.asarray(scene.pos[1:, :2]),
                           axis=-1)
    assert moved.max() < 0.03


def test_nan_action_and_divergence_fail_only_that_episode(env, grasp_rollout, step3):
    _, st, _ = grasp_rollout          # 3 envs holding the bread; reuse them (no new compile)
    f = jnp.zeros_like(st.done)
    st = st.replace(done=f, success=f, failed=f, knocked=f, t=jnp.zeros_like(st.t),
                    hold=jnp.zeros_like(st.hold))
    # env 2: an exploding velocity (physics divergence); env 1: a NaN action
    st = st.replace(data=st.data.replace(qvel=st.data.qvel.at[2, 0].set(1e9)))
    act = jnp.zeros((3, 17), jnp.float32).at[:, 9:16].set(st.data.ctrl[:, :7]).at[:, 16].set(1)
    act = act.at[1, 4].set(jnp.nan)
    for _ in range(3):
        st = step3(st, act)
    assert st.failed.tolist() == [False, True, True]
    assert st.done.tolist()[1:] == [True, True] and not bool(st.success[1])
    assert bool(st.success[0]) or not bool(st.done[0])  # env 0 still holds the bread: may win
    assert np.isfinite(np.asarray(st.data.qpos)[:2]).all()
    assert int(st.t[1]) == 1 and int(st.t[2]) == 1 and int(st.t[0]) >= 3 - int(st.done[0])
    obs = jax.vmap(env.observe)(st)
    assert obs["state"].shape == (3, 17) and obs["state"].dtype == jnp.float32
    assert np.isfinite(np.asarray(obs["state"])[:2]).all()


def test_action_width_is_checked(env):
    prior = sc.make_prior("basic")
    st = env.reset(sc.seed_key(0), sc.sample(sc.seed_key(0), prior))
    with pytest.raises(ValueError, match="17"):
        env.step(st, jnp.zeros(16))
    with pytest.raises(ValueError, match="17"):
        jax.vmap(env.step)(jax.tree_util.tree_map(lambda x: x[None], st), jnp.zeros((1, 18)))


def test_envs_of_one_world_share_one_mjx_model(env):
    """Every env of a world holds the same MJX model object. MJX keeps the model's index arrays
    as static metadata compared by content, so with a model apiece a second env's rollout took
    the first's cached traces and lowered to other HLO: the persistent cache missed it across
    processes (test_closed_loop_checks' expert rerun is this file's grasp rollout)."""
    from posa_jax.sim.env import GraspEnv
    again = GraspEnv(env.cfg)
    assert again.mjx_model is env.mjx_model
    other = env.cfg.copy_and_resolve_references()
    other.num_slots = 2
    assert GraspEnv(other).mjx_model.nbody == env.mjx_model.nbody - 3
