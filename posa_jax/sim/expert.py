"""Scripted, jittable, teleop-like grasp expert and a batched rollout.

Phases: APPROACH (to a hover point above the target, possibly to a slightly wrong spot first),
ALIGN (the exact hover point), DESCEND, CLOSE (gripper shut, hold still), LIFT. The operator's
command is a TCP pose target (p_cmd, R_cmd) moved toward the phase goal under a speed limit
with a proportional slow-down near the goal; R_cmd is top-down with a yaw that turns toward the
object's grasp yaw (folded into [-pi/2, pi/2]: a parallel jaw is symmetric).

Teleop-like variation, drawn per episode from the rng: top speed, descent speed, slow-down gain,
hover height (never below ``safe_height``: pads 3 cm above the tallest object), lift height,
closing time, an Ornstein-Uhlenbeck jitter on the commanded position (smaller during the
descent), and with probability ``p_correction`` an approach that first
aims 1-2.5 cm off and is then corrected.

Joint targets come from one damped-least-squares step of differential IK per control step,
on MJX Jacobians (``mjx.jac``) of the TCP at the current (refreshed) state, with a null-space
pull toward the home posture: dq = J^T (J J^T + lam^2 I)^-1 e + (I - J^+ J) k (q_home - q).
The action is [p_cmd 3, rot6d(R_cmd) 6, q + dq 7, gripper 1].
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
from mujoco import mjx

from posa_jax.sim import assets, rollout as rollout_lib
from posa_jax.sim.env import GraspEnv, EnvState, rot6d

APPROACH, ALIGN, DESCEND, CLOSE, LIFT = range(5)
_DAMP = 0.05
_NULL_GAIN = 0.05


@flax.struct.dataclass
class ExpertState:
    """Per-episode expert memory (leading [B] for batches)."""
    phase: jax.Array      # [] int32
    timer: jax.Array      # [] int32 steps in the current phase
    p_cmd: jax.Array      # [3] float32 commanded TCP position
    yaw_cmd: jax.Array    # [] float32 commanded hand yaw
    noise: jax.Array      # [3] float32 OU state
    rng: jax.Array        # PRNG key
    v_max: jax.Array      # [] m/s
    v_desc: jax.Array     # [] m/s
    gain: jax.Array       # [] 1/s slow-down gain
    hover: jax.Array      # [] m above the grasp point
    lift: jax.Array       # [] m
    close_steps: jax.Array  # [] int32
    noise_std: jax.Array  # [] m
    offset: jax.Array     # [2] m approach error (zero if no correction this episode)
    yaw_off: jax.Array = 0.0  # [] rad executed-yaw perturbation (``yaw_noise``; not in labels)


def _yaw_of_quat(q):
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def topdown_rot(yaw):
    """[3,3] hand rotation: z down, fingers closing along (-sin yaw, cos yaw, 0)."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    x = jnp.stack([-c, -s, 0.0])
    y = jnp.stack([-s, c, 0.0])
    z = jnp.array([0.0, 0.0, -1.0])
    return jnp.stack([x, y, z], -1)


def _fold(yaw):
    return jnp.mod(yaw + jnp.pi / 2, jnp.pi) - jnp.pi / 2


def tcp_yaw(R):
    """[..., 3, 3] hand rotation -> [...] its yaw, the inverse of ``topdown_rot`` (for a hand
    pointing down; the closing axis is (-sin yaw, cos yaw, 0))."""
    return jnp.arctan2(-R[..., 1, 0], -R[..., 0, 0])


def yaw_gap(a, b):
    """[] |a - b| folded to [0, pi/2]: a parallel-jaw grasp is the same turned by pi."""
    return jnp.abs(_fold(a - b))


class Expert:
    """Holds the env (static); ``init`` and ``act`` are pure in their array arguments."""

    def __init__(self, env: GraspEnv, p_correction: float = 0.3, yaw_noise: float = 0.0):
        """``yaw_noise`` > 0 (rad): DART-style perturbations of the executed hand yaw (an
        Ornstein-Uhlenbeck process of that stationary std, off from the close on). The recorded
        action keeps the clean commanded yaw, so the demos show the turn back from wherever the
        hand is, and the hand's yaw stops telling the grasp yaw once the expert has turned."""
        self.env = env
        self.yaw_noise = float(yaw_noise)
        self.p_correction = float(p_correction)
        self.q_home = jnp.asarray(assets.HOME_QPOS, jnp.float32)
        self.dt = float(env.cfg.substeps) * assets.TIMESTEP

    def init(self, rng: jax.Array, state: EnvState) -> ExpertState:
        ks = jax.random.split(rng, 12)
        u = lambda k, lo, hi: jax.random.uniform(k, (), jnp.float32, lo, hi)  # noqa: E731
        ang = u(ks[8], -jnp.pi, jnp.pi)
        corr = jax.random.bernoulli(ks[7], self.p_correction)
        offset = jnp.where(corr, u(ks[10], 0.01, 0.025), 0.0) * jnp.stack(
            [jnp.cos(ang), jnp.sin(ang)])
        ee = state.data.site_xpos[self.env.ids.tcp_site]
        rot = state.data.site_xmat[self.env.ids.tcp_site].reshape(3, 3)
        yaw0 = jnp.arctan2(-rot[0, 1], rot[1, 1])
        return ExpertState(
            phase=jnp.array(APPROACH, jnp.int32), timer=jnp.array(0, jnp.int32),
            p_cmd=ee.astype(jnp.float32), yaw_cmd=yaw0.astype(jnp.float32),
            noise=jnp.zeros(3, jnp.float32), rng=ks[0],
            v_max=u(ks[1], 0.18, 0.32), v_desc=u(ks[2], 0.12, 0.2), gain=u(ks[3], 2.5, 5.0),
            hover=u(ks[4], 0.06, 0.12), lift=u(ks[5], 0.10, 0.15),
            close_steps=jax.random.randint(ks[6], (), 6, 11).astype(jnp.int32),
            noise_std=u(ks[11], 0.0008, 0.0025), offset=offset.astype(jnp.float32),
            yaw_off=jnp.zeros((), jnp.float32))

    def grasp_pose(self, state: EnvState):
        """(grasp point [3], folded grasp yaw []) of the target from its current pose."""
        i, env = self.env.ids, self.env
        oid = state.scene.obj_id[0]
        body = i.obj_body[0]
        xy = state.data.xpos[body, :2]
        yaw = _yaw_of_quat(state.data.xquat[body]) + env.cat["grasp_yaw"][oid]
        gz = jnp.maximum(env.cat["grasp_z"][oid], 0.012)
        return jnp.concatenate([xy, gz[None]]), _fold(yaw)

    def safe_height(self, state: EnvState):
        """[] TCP height that keeps the pads 3 cm above every active object's top."""
        cat, sc = self.env.cat, state.scene
        top = jnp.where(sc.active, cat["height"][sc.obj_id], 0.0).max()
        return top + 0.034

    def ik(self, d: mjx.Data, p_cmd, R_cmd):
        """One DLS step: joint targets [7] that move the TCP toward (p_cmd, R_cmd)."""
        env, i = self.env, self.env.ids
        ee = d.site_xpos[i.tcp_site]
        R = d.site_xmat[i.tcp_site].reshape(3, 3)
        jacp, jacr = mjx.jac(env.mjx_model, d, ee, i.hand_body)
        J = jnp.concatenate([jacp[i.arm_dof].T, jacr[i.arm_dof].T], 0)  # [6,7]
        e_p = jnp.clip(p_cmd - ee, -0.05, 0.05)
        e_r = 0.5 * jnp.sum(jnp.cross(R.T, R_cmd.T), 0)  # sum_i R[:, i] x R_cmd[:, i]
        e = jnp.concatenate([e_p, jnp.clip(e_r, -0.3, 0.3)])
        JJt = J @ J.T + (_DAMP ** 2) * jnp.eye(6)
        Jpinv = J.T @ jnp.linalg.solve(JJt, jnp.eye(6))
        q = d.qpos[i.arm_qpos]
        dq = Jpinv @ e + (jnp.eye(7) - Jpinv @ J) @ (_NULL_GAIN * (self.q_home - q))
        return jnp.clip(q + dq, env.q_lo, env.q_hi)

    def act(self, est: ExpertState, state: EnvState):
        """(action [17] float32, next ExpertState)."""
        d = state.data
        ee = d.site_xpos[self.env.ids.tcp_site]
        grasp, yaw_goal = self.grasp_pose(state)
        hover = grasp.at[2].set(jnp.maximum(grasp[2] + est.hover, self.safe_height(state)))
        off = jnp.concatenate([est.offset, jnp.zeros(1)])
        lift = grasp + jnp.stack([0.0, 0.0, est.lift])
        ph = est.phase
        goal = jnp.select([ph == APPROACH, ph == ALIGN, ph == DESCEND, ph == CLOSE],
                          [hover + off, hover, grasp, est.p_cmd], lift)
        vmax = jnp.where((ph == DESCEND) | (ph == LIFT), est.v_desc, est.v_max)
        ramp = jnp.clip((est.timer + 1) / 4.0, 0.25, 1.0)  # ease in after a phase change
        delta = goal - est.p_cmd
        dist = jnp.linalg.norm(delta)
        speed = jnp.minimum(vmax * ramp, est.gain * dist)
        step = jnp.where(dist > 1e-6, delta / jnp.maximum(dist, 1e-6), 0.0) * speed * self.dt
        p_cmd = est.p_cmd + step
        rng, kn = jax.random.split(est.rng)
        scale = jnp.where(ph == APPROACH, 1.0, jnp.where(ph == ALIGN, 0.5, 0.2))
        noise = 0.8 * est.noise + est.noise_std * scale * jax.random.normal(kn, (3,))
        noise = jnp.where(ph == CLOSE, 0.0, noise)
        dyaw = _fold(yaw_goal - est.yaw_cmd)
        yaw_cmd = est.yaw_cmd + jnp.clip(dyaw, -1.5 * self.dt, 1.5 * self.dt)
        R_cmd = topdown_rot(yaw_cmd)
        target = p_cmd + noise
        yaw_off = est.yaw_off
        if self.yaw_noise > 0:  # static: without it the key stream is the one it always was
            rng, ky = jax.random.split(rng)
            yaw_off = 0.95 * yaw_off + self.yaw_noise * jnp.sqrt(1 - 0.95 ** 2) * \
                jax.random.normal(ky, ())
            yaw_off = jnp.where(ph >= CLOSE, 0.0, yaw_off).astype(jnp.float32)
        q_t = self.ik(d, target, topdown_rot(yaw_cmd + yaw_off) if self.yaw_noise > 0 else R_cmd)
        # phase transitions on the measured TCP
        err = jnp.linalg.norm(ee - goal)
        cmd_at_goal = dist < 1e-3
        yaw_ok = jnp.abs(dyaw) < 0.05
        nxt = jnp.select(
            [(ph == APPROACH) & cmd_at_goal & (err < 0.015),
             (ph == ALIGN) & cmd_at_goal & (err < 0.006) & yaw_ok,
             (ph == DESCEND) & cmd_at_goal & ((err < 0.005) | (est.timer > 60)),
             (ph == CLOSE) & (est.timer >= est.close_steps)],
            [ALIGN, DESCEND, CLOSE, LIFT], ph).astype(jnp.int32)
        nxt = jnp.where((ph == APPROACH) & (est.timer > 60), ALIGN, nxt)
        nxt = jnp.where((ph == ALIGN) & (est.timer > 40), DESCEND, nxt)
        timer = jnp.where(nxt == ph, est.timer + 1, 0).astype(jnp.int32)
        grip = jnp.where(ph >= CLOSE, 1.0, 0.0)
        action = jnp.concatenate([target, rot6d(R_cmd), q_t, grip[None]]).astype(jnp.float32)
        return action, est.replace(phase=nxt, timer=timer, p_cmd=p_cmd, yaw_cmd=yaw_cmd,
                                   noise=noise, rng=rng, yaw_off=yaw_off)


def make_rollout(env: GraspEnv, expert: Expert, num_steps: int, with_obs: bool = True):
    """Batched expert rollout: fn(env_keys [B,2], expert_keys [B,2], scenes [B]) ->
    (final EnvState, traj dict of [T, B, ...]: obs (if with_obs), action, success, done,
    failed, phase, obj_pos [T,B,S,3], state [T,B,17] (the robot state the action was computed
    from, as obs' state, also without the cameras)).

    One lax.scan over steps (``sim.rollout``), vmap over envs; jit the result. Recorded obs at
    step t are the observation the action at step t was computed from.
    """
    go_on = make_rollout_from(env, expert, num_steps, with_obs)

    def rollout(env_keys, expert_keys, scenes):
        return go_on(jax.vmap(env.reset)(env_keys, scenes), expert_keys)

    return rollout


def make_rollout_from(env: GraspEnv, expert: Expert, num_steps: int, with_obs: bool = True):
    """The expert taking over given env states: fn(states [B], expert_keys [B,2], phase=None
    [B] int32) -> (final EnvState, traj) as ``make_rollout``. ``phase`` overrides the phase
    ``Expert.init`` starts in (APPROACH); e.g. LIFT for a hand already closed on the object
    (``posa_jax.recovery``)."""
    def record(st, act, nst, est, t):
        obs = jax.vmap(env.observe)(st) if with_obs else {}
        state = obs["state"] if with_obs else jax.vmap(lambda s: env.proprio(s.data)[0])(st)
        return dict(obs=obs, action=act, success=nst.success, done=st.done,
                    failed=nst.failed, phase=est.phase,
                    obj_pos=nst.data.xpos[:, env.ids.obj_body], state=state)

    def rollout(states, expert_keys, phase=None):
        est = jax.vmap(expert.init)(expert_keys, states)
        if phase is not None:
            est = est.replace(phase=jnp.asarray(phase, jnp.int32))
        st, _, _, traj = rollout_lib.run(env, rollout_lib.expert_actor(expert), states, est,
                                         num_steps, rollout_lib.record_with(record))
        return st, traj

    return rollout
