"""Teleop-like scripted expert for multi-stage plans (``tasks.TaskSpec.plan``) and its rollout.

Each plan segment is one pick-and-place: APPROACH (hover above the grasp point, perhaps first
a little off and corrected), ALIGN, DESCEND, CLOSE, LIFT (straight up to a carry height that
clears every other object), CARRY (to above the place point), LOWER, OPEN, RETREAT (up); then
the next segment or DONE (hold still). Gripper events therefore come in close/open pairs, one
pair per segment, which is what the anchor targets follow (``posa_jax.anchors``).

Grasp points come from the live object pose and a local offset: the part the pads squeeze
(``grasp_z`` above the object's bottom, less GRASP_BELOW) and, for the carrot task, END_OFFSET along the object's
axis toward the named end. Place points: the lid's put-aside spot / the scene side point from
the Goal, the box's current centre, or the plate's current centre plus PLATE_GAP toward the
named side. The TCP releases ``drop`` above resting height (above the box top for 'in_box').

The same per-episode variation as the grasp expert (speeds, gains, hover and lift heights,
closing time, OU jitter, corrections); joint targets from the grasp expert's DLS IK.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

from posa_jax.sim import rollout as rollout_lib, tasks
from posa_jax.sim.env import rot6d
from posa_jax.sim.expert import Expert, _fold, _yaw_of_quat, topdown_rot
from posa_jax.sim.task_env import TaskEnv, TaskState

(APPROACH, ALIGN, DESCEND, CLOSE, LIFT, CARRY, LOWER, OPEN, RETREAT, DONE) = range(10)
PHASES = ("approach", "align", "descend", "close", "lift", "carry", "lower", "open",
          "retreat", "done")
PLACE_KINDS = ("aside", "in_box", "side", "plate_side")
GRASP_BELOW = 0.003  # m, aim the pads this far below the part's centre (pads above a round
#                      part's equator squeeze it out of the grip when the TCP sags)


@flax.struct.dataclass
class PlanExpertState:
    seg: jax.Array        # [] int32 current plan segment
    phase: jax.Array      # [] int32
    timer: jax.Array      # [] int32
    p_cmd: jax.Array      # [3]
    yaw_cmd: jax.Array    # []
    noise: jax.Array      # [3]
    rng: jax.Array
    v_max: jax.Array
    v_desc: jax.Array
    gain: jax.Array
    hover: jax.Array
    close_steps: jax.Array
    open_steps: jax.Array
    drop: jax.Array       # [] m release height above resting
    noise_std: jax.Array
    offset: jax.Array     # [2]


class PlanExpert(Expert):
    """``init`` / ``act`` pure in their arrays; the plan is the env's task spec (static)."""

    def __init__(self, env: TaskEnv, p_correction: float = 0.3):
        super().__init__(env, p_correction)
        plan = env.spec.plan
        self.num_segments = len(plan)
        self.seg_slot = jnp.asarray([s for s, _ in plan], jnp.int32)
        self.seg_kind = jnp.asarray([PLACE_KINDS.index(k) for _, k in plan], jnp.int32)

    def init(self, rng: jax.Array, state: TaskState) -> PlanExpertState:
        b = super().init(rng, state)
        k1, k2, k3 = jax.random.split(jax.random.fold_in(rng, 7), 3)
        return PlanExpertState(
            seg=jnp.array(0, jnp.int32), phase=b.phase, timer=b.timer, p_cmd=b.p_cmd,
            yaw_cmd=b.yaw_cmd, noise=b.noise, rng=b.rng, v_max=b.v_max, v_desc=b.v_desc,
            gain=b.gain, hover=b.hover, close_steps=b.close_steps,
            open_steps=jax.random.randint(k1, (), 5, 9).astype(jnp.int32),
            drop=jax.random.uniform(k2, (), jnp.float32, 0.004, 0.01),
            noise_std=b.noise_std, offset=b.offset)

    # ------------------------------------------------------------------ geometry
    def tops(self, state):
        """[S] current top height of each active object (0 for parked slots)."""
        c, sc, i = self.env.cat, state.scene, self.env.ids
        z = state.data.xpos[i.obj_body, 2] - c["rest_z"][sc.obj_id] + c["height"][sc.obj_id]
        return jnp.where(sc.active, z, 0.0)

    def grasp_of(self, state, slot):
        """(grasp point [3], folded yaw []) of slot ``slot`` (traced index)."""
        env, i = self.env, self.env.ids
        oid = state.scene.obj_id[slot]
        body = jnp.asarray(i.obj_body)[slot]
        pos, mat = state.data.xpos[body], state.data.xmat[body]
        ax = jnp.where(slot == 0, state.goal.end_sign * tasks.END_OFFSET, 0.0)
        local = jnp.stack([ax, 0.0, env.cat["grasp_z"][oid] - env.cat["rest_z"][oid]])
        point = pos + mat @ local
        point = point.at[2].set(jnp.maximum(point[2] - GRASP_BELOW, 0.012))
        yaw = _yaw_of_quat(state.data.xquat[body]) + env.cat["grasp_yaw"][oid]
        return point, _fold(yaw)

    def place_of(self, state, kind, slot):
        """[3] TCP release point of the current segment."""
        env, g = self.env, state.goal
        box_xy = state.data.xpos[env.ids.obj_body[1], :2]
        right = env.dirs["right"]
        sgn = jnp.where(g.side == tasks.SIDES.index("right"), 1.0, -1.0)
        xy = jnp.select([kind == 1, kind == 3], [box_xy, box_xy + sgn * tasks.PLATE_GAP * right],
                        g.place_xy)
        box_top = env.cat["height"][state.scene.obj_id[1]]
        surface = jnp.where(kind == 1, box_top, 0.0)
        oid = state.scene.obj_id[slot]
        return jnp.concatenate([xy, (surface + env.cat["grasp_z"][oid])[None]])

    # ------------------------------------------------------------------ act
    def act(self, est: PlanExpertState, state: TaskState):
        env, d = self.env, state.data
        seg = jnp.minimum(est.seg, self.num_segments - 1)
        slot, kind = self.seg_slot[seg], self.seg_kind[seg]
        ee = d.site_xpos[env.ids.tcp_site]
        grasp, yaw_goal = self.grasp_of(state, slot)
        tops = self.tops(state)
        safe = tops.max() + 0.034
        hover = grasp.at[2].set(jnp.maximum(grasp[2] + est.hover, safe))
        others = jnp.where(jnp.arange(tops.shape[0]) == slot, 0.0, tops).max()
        hang = env.cat["grasp_z"][state.scene.obj_id[slot]]
        carry_z = jnp.maximum(others + 0.035 + hang, 0.1)
        place = self.place_of(state, kind, slot)
        release = place.at[2].add(est.drop)
        carry_z = jnp.maximum(carry_z, release[2] + 0.04)
        off = jnp.concatenate([est.offset * (est.seg == 0), jnp.zeros(1)])
        ph = est.phase
        up = est.p_cmd.at[2].set(carry_z)
        goal = jnp.select(
            [ph == APPROACH, ph == ALIGN, ph == DESCEND, ph == LIFT, ph == CARRY, ph == LOWER,
             ph == RETREAT],
            [hover + off, hover, grasp, up, place.at[2].set(carry_z), release,
             est.p_cmd.at[2].set(jnp.maximum(release[2] + est.hover, safe))], est.p_cmd)
        slow = (ph == DESCEND) | (ph == LIFT) | (ph == LOWER)
        vmax = jnp.where(slow, est.v_desc, jnp.where(ph == CARRY, 0.7 * est.v_max, est.v_max))
        ramp = jnp.clip((est.timer + 1) / 4.0, 0.25, 1.0)
        delta = goal - est.p_cmd
        dist = jnp.linalg.norm(delta)
        speed = jnp.minimum(vmax * ramp, est.gain * dist)
        p_cmd = est.p_cmd + jnp.where(dist > 1e-6, delta / jnp.maximum(dist, 1e-6),
                                      0.0) * speed * self.dt
        rng, kn = jax.random.split(est.rng)
        scale = jnp.select([(ph == APPROACH) | (ph == CARRY), ph == ALIGN], [1.0, 0.5], 0.2)
        noise = 0.8 * est.noise + est.noise_std * scale * jax.random.normal(kn, (3,))
        noise = jnp.where((ph == CLOSE) | (ph == OPEN) | (ph == DONE), 0.0, noise)
        picking = ph <= DESCEND
        dyaw = jnp.where(picking, _fold(yaw_goal - est.yaw_cmd), 0.0)
        yaw_cmd = est.yaw_cmd + jnp.clip(dyaw, -1.5 * self.dt, 1.5 * self.dt)
        R_cmd = topdown_rot(yaw_cmd)
        target = p_cmd + noise
        q_t = self.ik(d, target, R_cmd)
        err = jnp.linalg.norm(ee - goal)
        at = dist < 1e-3
        tm = est.timer
        last = est.seg >= self.num_segments - 1
        nxt = jnp.select(
            [(ph == APPROACH) & ((at & (err < 0.015)) | (tm > 60)),
             (ph == ALIGN) & ((at & (err < 0.006) & (jnp.abs(dyaw) < 0.05)) | (tm > 40)),
             (ph == DESCEND) & at & ((err < 0.005) | (tm > 60)),
             (ph == CLOSE) & (tm >= est.close_steps),
             (ph == LIFT) & ((at & (err < 0.02)) | (tm > 60)),
             (ph == CARRY) & ((at & (err < 0.015)) | (tm > 90)),
             (ph == LOWER) & at & ((err < 0.012) | (tm > 30)),
             (ph == OPEN) & (tm >= est.open_steps),
             (ph == RETREAT) & ((at & (err < 0.02)) | (tm > 40))],
            [ALIGN, DESCEND, CLOSE, LIFT, CARRY, LOWER, OPEN, RETREAT,
             jnp.where(last, DONE, APPROACH)], ph).astype(jnp.int32)
        seg_next = est.seg + ((ph == RETREAT) & (nxt == APPROACH)).astype(jnp.int32)
        timer = jnp.where(nxt == ph, tm + 1, 0).astype(jnp.int32)
        grip = jnp.where((ph >= CLOSE) & (ph <= LOWER), 1.0, 0.0)
        action = jnp.concatenate([target, rot6d(R_cmd), q_t, grip[None]]).astype(jnp.float32)
        return action, est.replace(seg=seg_next, phase=nxt, timer=timer, p_cmd=p_cmd,
                                   yaw_cmd=yaw_cmd, noise=noise, rng=rng)


def make_rollout(env: TaskEnv, expert: PlanExpert, num_steps: int, with_obs: bool = True):
    """fn(env_keys [B,2], expert_keys [B,2], scenes [B], goals [B]) -> (final TaskState, traj
    of [T, B, ...]: obs (if with_obs), action, success, done, failed, stage [T,B,NS], phase,
    seg, obj_pos [T,B,S,3]). jit the result."""
    def record(st, act, nst, est, t):
        obs = jax.vmap(env.observe)(st) if with_obs else {}
        return dict(obs=obs, action=act, success=nst.success, done=st.done, failed=nst.failed,
                    stage=nst.stage, phase=est.phase, seg=est.seg,
                    obj_pos=nst.data.xpos[:, env.ids.obj_body])

    def rollout(env_keys, expert_keys, scenes, goals):
        st = jax.vmap(env.reset)(env_keys, scenes, goals)
        est = jax.vmap(expert.init)(expert_keys, st)
        st, _, _, traj = rollout_lib.run(env, rollout_lib.expert_actor(expert), st, est,
                                         num_steps, rollout_lib.record_with(record))
        return st, traj

    return rollout
