"""The grasp world as pure functions over a state pytree (MuJoCo-Playground style).

    env = GraspEnv(sim_config())
    state = env.reset(rng, scene)          # scene from posa_jax.sim.scene.sample
    state = env.step(state, action)        # action float32 [17]
    obs = env.observe(state)               # dict, see ``observe``
vmap over (rng, scene) / state for batches; jit the methods (self is static).

Action [17] (docs/design.md sec 3): ee position 3 + 6D rotation 6 + joint targets 7 + gripper 1.
The sim executes the joint targets (clipped to the joint ranges) and the gripper command
g in [0, 1] (0 open, 1 closed; each finger's position target is FINGER_MAX * (1 - g)); the ee
part is carried for the policy and ignored by the physics. One control step = ``substeps``
physics steps in one ``lax.scan``.

6D rotation (Zhou et al. 2019): the first two columns of the TCP's rotation matrix R (world
from TCP), column-major: (R00, R10, R20, R01, R11, R21).

Per-env object shape: the mjx.Model is shared; object geom sizes / poses / colours and masses
are written into the model from the scene inside every step (``model_for``), which vmaps into
a batched model. After the physics scan the kinematics (xpos, site, camera, com) are refreshed
so observations are consistent with qpos.

Episode end: success (target bottom >= lift_height above the table, speed < hold_speed for
hold_steps consecutive steps, no distractor displaced > distractor_tol in xy), failure
(physics divergence: non-finite state or |qacc| > max_qacc; or a non-finite action), or the
step limit. A finished episode's physics state is frozen (later steps are no-ops).
"""

from __future__ import annotations

import functools

import flax.struct
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from posa_jax.sim import assets, objects
from posa_jax.sim.scene import Scene

ACTION_DIM = 17
STATE_DIM = 17

try:  # the renderer is optional at import time (zero images without it)
    from posa_jax.sim import render as _render
except ImportError:  # pragma: no cover
    _render = None


@flax.struct.dataclass
class EnvState:
    """One env (leading [B] for batches)."""
    data: mjx.Data
    scene: Scene
    t: jax.Array          # [] int32 control steps taken
    init_pos: jax.Array   # [S,3] float32 object positions at reset
    hold: jax.Array       # [] int32 consecutive lifted-and-still steps
    success: jax.Array    # [] bool (latched)
    failed: jax.Array     # [] bool (latched): divergence or NaN action
    knocked: jax.Array    # [] bool (latched): a distractor was displaced
    done: jax.Array       # [] bool


def rot6d(mat: jax.Array) -> jax.Array:
    """[..., 3, 3] rotation -> [..., 6] first two columns (R00, R10, R20, R01, R11, R21)."""
    return jnp.concatenate([mat[..., :, 0], mat[..., :, 1]], -1)


def rot_from_6d(r6: jax.Array) -> jax.Array:
    """[..., 6] -> [..., 3, 3] by Gram-Schmidt (inverse of ``rot6d`` on rotations)."""
    a, b = r6[..., :3], r6[..., 3:]
    x = a / jnp.linalg.norm(a, axis=-1, keepdims=True).clip(1e-9)
    b = b - jnp.sum(x * b, -1, keepdims=True) * x
    y = b / jnp.linalg.norm(b, axis=-1, keepdims=True).clip(1e-9)
    return jnp.stack([x, y, jnp.cross(x, y)], -1)


def refresh(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """Position-dependent quantities consistent with d.qpos (xpos, sites, cameras, com)."""
    return mjx.camlight(m, mjx.com_pos(m, mjx.kinematics(m, d)))


# MJX's physics, traced once per process and world: a rollout's trace is mostly MJX (about
# 20 of a 30 s trace on a CPU), so every later rollout over the same world (another policy,
# with or without recorded frames, another GraspEnv of the same config) reuses these jaxprs
# instead of running MJX's Python again. ``inline``: their equations go into the caller's
# jaxpr as if traced there, so the compiled program is the one it was without them (nested
# calls instead made a filmed and a plain rollout drift 1e-3 apart at -O0).
_refresh = jax.jit(refresh, inline=True)
_mjx_step = jax.jit(mjx.step, inline=True)


@functools.lru_cache(maxsize=8)
def _shared_mjx_model(num_slots: int, box_pairs: tuple) -> mjx.Model:
    """The MJX model of ``assets.load_model``, put once per process and shared by every env of
    that world. MJX keeps the model's index arrays as static pytree metadata, compared by
    content; JAX's trace caches then hand a second env's trace the first env's arrays, and the
    program lowers to other HLO (the constants the two envs' arrays make are not merged). With
    one model object, a rollout lowers to the same program whichever env traces it first, so
    the persistent compilation cache finds it in another process. Treat as read-only."""
    return mjx.put_model(assets.load_model(num_slots, box_pairs))


class GraspEnv:
    """Static holder of the compiled model; all methods are pure in their array arguments."""

    def __init__(self, config):
        self.cfg = config
        self.box_pairs = tuple(tuple(int(v) for v in p) for p in config.get("box_pairs", ()))
        self.mj_model = assets.load_model(int(config.num_slots), self.box_pairs)
        self.mjx_model = _shared_mjx_model(int(config.num_slots), self.box_pairs)
        self.ids = assets.model_ids(self.mj_model)
        self.cat = {k: jnp.asarray(v) for k, v in objects.catalog_arrays().items()}
        self.substeps = int(config.substeps)
        self.height = self.width = int(config.image_size)
        lo, hi = np.asarray(assets.ARM_RANGE, np.float32).T
        self.q_lo, self.q_hi = jnp.asarray(lo), jnp.asarray(hi)
        d = mujoco.MjData(self.mj_model)
        mujoco.mj_resetDataKeyframe(self.mj_model, d, 0)
        mujoco.mj_forward(self.mj_model, d)
        self._data0 = mjx.put_data(self.mj_model, d)
        self.use_render = bool(config.render) and _render is not None
        self._render_base = _render.default_params(self.mj_model) if self.use_render else None

    # ---------------------------------------------------------------- model / appearance
    def model_for(self, scene: Scene) -> mjx.Model:
        """The shared model with this scene's object shapes, colours and masses written in."""
        m, i, c, o = self.mjx_model, self.ids, self.cat, scene.obj_id
        bx, cp, bd = i.obj_box_geom, i.obj_cap_geom, i.obj_body
        rgb_b = jnp.clip(c["box_rgba"][o, :3] + scene.obj_rgb_jitter, 0.0, 1.0)
        rgb_c = jnp.clip(c["cap_rgba"][o, :3] + scene.obj_rgb_jitter, 0.0, 1.0)
        ones = jnp.ones_like(rgb_b[:, :1])
        return m.replace(
            geom_size=m.geom_size.at[bx].set(c["box_size"][o]).at[cp].set(c["cap_size"][o]),
            geom_pos=m.geom_pos.at[bx].set(c["box_pos"][o]).at[cp].set(c["cap_pos"][o]),
            geom_quat=m.geom_quat.at[bx].set(c["box_quat"][o]).at[cp].set(c["cap_quat"][o]),
            geom_rbound=m.geom_rbound.at[bx].set(c["box_rbound"][o])
            .at[cp].set(c["cap_rbound"][o]),
            geom_aabb=m.geom_aabb.at[bx].set(c["box_aabb"][o]).at[cp].set(c["cap_aabb"][o]),
            geom_rgba=m.geom_rgba.at[bx].set(jnp.concatenate([rgb_b, ones], -1))
            .at[cp].set(jnp.concatenate([rgb_c, ones], -1)),
            body_mass=m.body_mass.at[bd].set(c["mass"][o]),
            body_inertia=m.body_inertia.at[bd].set(c["inertia"][o]))

    def mj_model_for(self, scene: Scene) -> mujoco.MjModel:
        """Host-side MuJoCo C model of one (unbatched) scene, e.g. for parity tests or
        mujoco.Renderer. Recompiled from the MJCF with the scene's object parts, so MuJoCo C's
        compile-time bounding volumes (geom_aabb, per-body BVH) match the shapes; patching a
        compiled model's geom_size would leave the BVH stale and lose contacts."""
        spec = mujoco.MjSpec.from_string(assets.build_mjcf(int(self.cfg.num_slots),
                                                           self.box_pairs))
        m = self.model_for(scene)
        fields = {f: np.asarray(getattr(m, f), np.float64) for f in (
            "geom_size", "geom_pos", "geom_quat", "geom_rgba", "body_mass", "body_inertia")}
        for k in range(len(self.ids.obj_body)):
            for part, gid in (("box", self.ids.obj_box_geom[k]), ("cap", self.ids.obj_cap_geom[k])):
                g = spec.geom(f"obj{k}_{part}")
                g.size, g.pos = fields["geom_size"][gid], fields["geom_pos"][gid]
                g.quat, g.rgba = fields["geom_quat"][gid], fields["geom_rgba"][gid]
            b = spec.body(f"obj{k}")
            b.mass = float(fields["body_mass"][self.ids.obj_body[k]])
            b.inertia = fields["body_inertia"][self.ids.obj_body[k]]
        return spec.compile()

    def render_params(self, model: mjx.Model, scene: Scene):
        """render.RenderParams of this scene (object colours, visibility, light, patterns)."""
        p, i = self._render_base, self.ids
        vis = p.geom_visible.at[i.obj_box_geom].set(scene.active).at[i.obj_cap_geom].set(
            scene.active)
        return p.replace(
            geom_rgb=model.geom_rgba[:, :3].astype(jnp.float32), geom_visible=vis,
            light_dir=scene.light_dir, light_rgb=scene.light_rgb,
            light_intensity=scene.light_intensity, ambient=jnp.full(3, scene.ambient),
            pattern_id=jnp.stack([scene.table_pattern, scene.floor_pattern]),
            pattern_rgb_a=jnp.stack([scene.table_rgb[0], scene.floor_rgb[0]]),
            pattern_rgb_b=jnp.stack([scene.table_rgb[1], scene.floor_rgb[1]]),
            pattern_scale=jnp.asarray([0.05, 0.25], jnp.float32))

    # ---------------------------------------------------------------- reset / step
    def reset(self, rng: jax.Array, scene: Scene) -> EnvState:
        """Home arm (joints jittered by up to 0.03 rad), open gripper, objects at scene poses."""
        i, d = self.ids, self._data0
        qarm = jnp.asarray(assets.HOME_QPOS, jnp.float32) + jax.random.uniform(
            rng, (7,), jnp.float32, -0.03, 0.03)
        qpos = d.qpos.at[i.arm_qpos].set(qarm)
        obj = jnp.concatenate([scene.pos, scene.quat], -1)  # [S,7]
        qpos = qpos.at[i.obj_qpos[:, None] + jnp.arange(7)].set(obj)
        ctrl = d.ctrl.at[:7].set(qarm)
        data = d.replace(qpos=qpos, qvel=jnp.zeros_like(d.qvel), ctrl=ctrl)
        data = _refresh(self.model_for(scene), data)
        f, b = jnp.array(False), jnp.array(0, jnp.int32)
        return EnvState(data=data, scene=scene, t=b, init_pos=scene.pos, hold=b, success=f,
                        failed=f, knocked=f, done=f)

    def ctrl_from_action(self, action: jax.Array, fallback: jax.Array):
        """[17] action -> ([nu] ctrl, [] bool action_bad). A non-finite action keeps fallback."""
        bad = ~jnp.all(jnp.isfinite(action))
        q = jnp.clip(action[9:16], self.q_lo, self.q_hi)
        g = jnp.clip(action[16], 0.0, 1.0)
        fing = assets.FINGER_MAX * (1.0 - g)
        ctrl = jnp.concatenate([q, jnp.stack([fing, fing])]).astype(fallback.dtype)
        return jnp.where(bad, fallback, ctrl), bad

    def physics(self, m: mjx.Model, data: mjx.Data) -> mjx.Data:
        """`substeps` mjx.step calls in one lax.scan, then refreshed kinematics."""
        data, _ = jax.lax.scan(lambda d, _: (_mjx_step(m, d), None), data, None,
                               length=self.substeps)
        return _refresh(m, data)

    def advance(self, state, action: jax.Array):
        """The physics part of a step shared by every task: validates the [17] action, runs
        the substeps and freezes a finished or diverged episode. -> (data, failed)."""
        action = jnp.asarray(action)
        if action.ndim != 1 or action.shape[-1] != ACTION_DIM:
            raise ValueError(f"action must have shape [{ACTION_DIM}] (ee pos 3 + rot6d 6 + "
                             f"joints 7 + gripper 1) per env, got {action.shape}")
        m = self.model_for(state.scene)
        ctrl, bad = self.ctrl_from_action(action.astype(jnp.float32), state.data.ctrl)
        new = self.physics(m, state.data.replace(ctrl=ctrl))
        diverged = ~(jnp.all(jnp.isfinite(new.qpos)) & jnp.all(jnp.isfinite(new.qvel))
                     & jnp.all(jnp.abs(new.qacc) < self.cfg.max_qacc))
        keep_old = state.done | diverged
        data = jax.tree_util.tree_map(lambda a, b: jnp.where(keep_old, a, b), state.data, new)
        return data, state.failed | ((bad | diverged) & ~state.done)

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        """Applies one control step. action: [17] (ValueError on another width)."""
        cfg, i, scene = self.cfg, self.ids, state.scene
        data, failed = self.advance(state, action)
        # success bookkeeping
        xpos = data.xpos[i.obj_body]                                       # [S,3]
        rest = self.cat["rest_z"][scene.obj_id[0]]
        lifted = xpos[0, 2] - rest >= cfg.lift_height
        speed = jnp.linalg.norm(data.qvel[i.obj_dof[0]:i.obj_dof[0] + 3])
        moved = jnp.linalg.norm(xpos[1:, :2] - state.init_pos[1:, :2], axis=-1)
        knocked = state.knocked | jnp.any(scene.active[1:] & (moved > cfg.distractor_tol))
        still = lifted & (speed < cfg.hold_speed) & ~knocked
        hold = jnp.where(still, state.hold + 1, 0).astype(jnp.int32)
        success = state.success | ((hold >= cfg.hold_steps) & ~failed & ~state.done)
        t = state.t + jnp.where(state.done, 0, 1).astype(jnp.int32)
        done = state.done | success | failed | (t >= cfg.episode_length)
        return state.replace(data=data, t=t, hold=hold, success=success, failed=failed,
                             knocked=knocked, done=done)

    # ---------------------------------------------------------------- observations
    def camera_matrices(self, m: mjx.Model, d: mjx.Data):
        """K [2,3,3], world-from-camera pose [2,4,4] (OpenCV: x right, y down, z forward)."""
        if _render is not None:
            return _render.camera_matrices(m, d, tuple(int(c) for c in self.ids.cam),
                                           self.height, self.width)
        cam = jnp.asarray(self.ids.cam)
        f = 0.5 * self.height / jnp.tan(0.5 * jnp.deg2rad(jnp.asarray(m.cam_fovy)[cam]))
        z, one = jnp.zeros_like(f), jnp.ones_like(f)
        K = jnp.stack([jnp.stack([f, z, z + 0.5 * self.width], -1),
                       jnp.stack([z, f, z + 0.5 * self.height], -1),
                       jnp.stack([z, z, one], -1)], -2)
        rot = d.cam_xmat[cam].reshape(-1, 3, 3) * jnp.array([1.0, -1.0, -1.0])
        pose = jnp.zeros((2, 4, 4)).at[:, :3, :3].set(rot).at[:, :3, 3].set(d.cam_xpos[cam])
        return K.astype(jnp.float32), pose.at[:, 3, 3].set(1.0).astype(jnp.float32)

    def proprio(self, d: mjx.Data):
        """(state [17] float32, ee_pos [3], ee_rot [3,3]) from the TCP site."""
        i = self.ids
        ee = d.site_xpos[i.tcp_site]
        rot = d.site_xmat[i.tcp_site].reshape(3, 3)
        opening = d.qpos[i.finger_qpos].sum()[None]
        st = jnp.concatenate([d.qpos[i.arm_qpos], opening, ee, rot6d(rot)])
        return st.astype(jnp.float32), ee.astype(jnp.float32), rot

    def observe(self, state: EnvState) -> dict:
        """dict(head_image, wrist_image uint8 [H,W,3], state float32 [17], ee_pos [3],
        gripper_closed bool [], cam_K [2,3,3], cam_pose [2,4,4])."""
        d = state.data
        m = self.model_for(state.scene)
        st, ee, _ = self.proprio(d)
        K, pose = self.camera_matrices(m, d)
        if self.use_render:
            out = _render.render(m, d, self.render_params(m, state.scene),
                                 tuple(int(c) for c in self.ids.cam), self.height, self.width)
            head, wrist = out["rgb"][0], out["rgb"][1]
        else:
            head = wrist = jnp.zeros((self.height, self.width, 3), jnp.uint8)
        closed = d.ctrl[7] < 0.5 * assets.FINGER_MAX
        return dict(head_image=head, wrist_image=wrist, state=st, ee_pos=ee,
                    gripper_closed=closed, cam_K=K, cam_pose=pose)
