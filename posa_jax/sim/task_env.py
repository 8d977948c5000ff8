"""Env of the long-horizon and spatial tasks (``tasks.py``): the grasp world plus stage detection.

    env = TaskEnv(sim_config(), "box_long")
    scene, goal = tasks.sample(rng, tasks.make_prior("box_long"))
    state = env.reset(rng, scene, goal); state = env.step(state, action)

A subclass of ``GraspEnv``: the same MJCF, slots, per-env object shapes, physics step, renderer
and observations (so the MJX cost per step is the grasp world's plus, for box_long, one box-box
pair lid-on-box); reset/step's bookkeeping differs, and ``model_for`` adds a small rotational
damping to the objects (rolling resistance, which MuJoCo's condim-3 contacts lack). A separate class rather than a mode of
GraspEnv keeps the grasp path's compiled step and outputs untouched.

Stages (latched, in the order of ``spec.stages``; one counts only after the previous ones):
  held(k): gripper closed, TCP within 8 cm of slot k, slot k raised >= lift above its start.
  resting(k): gripper open, slot k on the table (bottom < 1 cm up) and slower than hold_speed.
  open_put_down: the lid was held (raised 3 cm) and now rests on the table >= 12 cm from the box
  pick_up: held(0) with the config's lift_height
  put_in: resting(0) with its centre inside the box's footprint
  at_side: resting(0) at least SIDE_MARGIN past the scene centre along the named direction
  pick_end: held(0) with the TCP >= 1.5 cm from the object's centre toward the named end
  place_side: resting(0), >= 9 cm from the plate centre on the named side, within 10 cm across
The last stage must hold for ``hold_steps`` consecutive steps; success = all stages.
"""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp
import ml_collections

from posa_jax.sim import assets, tasks
from posa_jax.sim.env import GraspEnv
from posa_jax.sim.scene import Scene

LID_LIFT = 0.03
LID_CLEAR = 0.12
HELD_RADIUS = 0.08
REST_EPS = 0.01
END_MIN = 0.01
PLATE_SIDE_MIN, PLATE_ACROSS_MAX = 0.09, 0.10
ROLL_DAMPING = 0.002  # N m s/rad on the objects' rotational dofs: a rolling-resistance proxy


@flax.struct.dataclass
class TaskState:
    """One env of a task (leading [B] for batches). Field names shared with EnvState."""
    data: object
    scene: Scene
    goal: tasks.Goal
    t: jax.Array          # [] int32
    init_pos: jax.Array   # [S,3]
    stage: jax.Array      # [NS] bool latched stage flags
    lid_held: jax.Array   # [] bool latched: the lid was lifted off the box
    hold: jax.Array       # [] int32 consecutive steps the last stage's test held
    success: jax.Array    # [] bool
    failed: jax.Array     # [] bool
    knocked: jax.Array    # [] bool (always False: no distractors in these scenes)
    done: jax.Array       # [] bool


def task_sim_config(base: ml_collections.ConfigDict, task: str) -> ml_collections.ConfigDict:
    """Copy of a sim config with the task's overrides (contact pairs, episode length)."""
    c = ml_collections.ConfigDict(base.to_dict())
    for k, v in tasks.sim_overrides(task).items():
        c[k] = v
    return c


class TaskEnv(GraspEnv):
    def __init__(self, config, task: str):
        self.spec = tasks.get_task(task)
        super().__init__(task_sim_config(config, task))
        self.num_stages = len(self.spec.stages)
        d = tasks.head_directions()
        self.dirs = {k: jnp.asarray(v, jnp.float32) for k, v in d.items()}
        self.side_dirs = jnp.stack([self.dirs[s] for s in tasks.SIDES])        # [3, 2]
        self.side_margin = jnp.asarray([tasks.SIDE_MARGIN[s] for s in tasks.SIDES])

    def model_for(self, scene: Scene):
        """The grasp world's per-scene model plus ROLL_DAMPING on every slot's rotational dofs:
        without rolling friction a released capsule (the carrot) rolls on across the table."""
        m = super().model_for(scene)
        rot = (self.ids.obj_dof[:, None] + jnp.arange(3, 6)[None]).reshape(-1)
        return m.replace(dof_damping=m.dof_damping.at[rot].set(ROLL_DAMPING))

    def reset(self, rng: jax.Array, scene: Scene, goal: tasks.Goal) -> TaskState:
        base = super().reset(rng, scene)
        f, z = jnp.array(False), jnp.array(0, jnp.int32)
        return TaskState(data=base.data, scene=scene, goal=goal, t=z, init_pos=scene.pos,
                         stage=jnp.zeros(self.num_stages, bool), lid_held=f, hold=z,
                         success=f, failed=f, knocked=f, done=f)

    # ------------------------------------------------------------------ stage tests
    def _probes(self, state: TaskState, data):
        i, sc = self.ids, state.scene
        xpos = data.xpos[i.obj_body]                                  # [S,3]
        rest = self.cat["rest_z"][sc.obj_id]
        tcp = data.site_xpos[i.tcp_site]
        closed = data.ctrl[7] < 0.5 * assets.FINGER_MAX
        lin = jnp.stack([data.qvel[a:a + 3] for a in i.obj_dof.tolist()])
        speed = jnp.linalg.norm(lin, axis=-1)
        near = jnp.linalg.norm(xpos - tcp, axis=-1) < HELD_RADIUS
        raised = xpos[:, 2] - state.init_pos[:, 2]
        on_table = xpos[:, 2] - rest < REST_EPS
        resting = ~closed & on_table & (speed < self.cfg.hold_speed)
        return dict(xpos=xpos, tcp=tcp, closed=closed, near=near, raised=raised,
                    resting=resting)

    def stage_tests(self, state: TaskState, data):
        """([NS] bool instantaneous tests, lid_held latch) for the spec's stages."""
        p, g, name = self._probes(state, data), state.goal, self.spec.name
        held0 = p["closed"] & p["near"][0] & (p["raised"][0] >= self.cfg.lift_height)
        xy0 = p["xpos"][0, :2]
        lid_held = state.lid_held
        if name == "box_long":
            lid_held = lid_held | (p["closed"] & p["near"][2] & (p["raised"][2] >= LID_LIFT))
            box = p["xpos"][1, :2]
            lid_off = jnp.linalg.norm(p["xpos"][2, :2] - box) > LID_CLEAR
            rot = data.xmat[self.ids.obj_body[1]][:2, :2]
            local = rot.T @ (xy0 - box)
            half = self.cat["box_size"][state.scene.obj_id[1], :2]
            inside = jnp.all(jnp.abs(local) < half)
            tests = [lid_held & lid_off & p["resting"][2], held0, p["resting"][0] & inside]
        elif name == "place_side":
            side = jnp.maximum(g.side, 0)
            score = jnp.dot(xy0 - jnp.asarray(tasks.SCENE_CENTER), self.side_dirs[side])
            tests = [held0, p["resting"][0] & (score > self.side_margin[side])]
        elif name == "carrot_plate":
            want = jnp.where(g.end == tasks.ENDS.index("upper"), 1.0, -1.0)
            toward = jnp.dot(p["tcp"][:2] - xy0, self.dirs["top"]) * want
            d = xy0 - p["xpos"][1, :2]
            sgn = jnp.where(g.side == tasks.SIDES.index("right"), 1.0, -1.0)
            along = jnp.dot(d, self.dirs["right"]) * sgn
            across = jnp.abs(jnp.dot(d, self.dirs["top"]))
            tests = [held0 & (toward > END_MIN),
                     p["resting"][0] & (along > PLATE_SIDE_MIN) & (across < PLATE_ACROSS_MAX)]
        else:  # pragma: no cover
            raise ValueError(f"no stage tests for task {name!r}")
        return jnp.stack(tests), lid_held

    # ------------------------------------------------------------------ step
    def step(self, state: TaskState, action: jax.Array) -> TaskState:
        cfg = self.cfg
        data, failed = self.advance(state, action)
        tests, lid_held = self.stage_tests(state, data)
        live = ~state.done & ~failed
        stage, prev = [], jnp.array(True)
        last = self.num_stages - 1
        hold = state.hold
        for s in range(self.num_stages):
            ok = prev & tests[s]
            if s == last:
                hold = jnp.where(ok, state.hold + 1, 0).astype(jnp.int32)
                ok = hold >= cfg.hold_steps
            now = state.stage[s] | (ok & live)
            stage.append(now)
            prev = now
        stage = jnp.stack(stage)
        success = stage[-1]
        t = state.t + jnp.where(state.done, 0, 1).astype(jnp.int32)
        done = state.done | success | failed | (t >= cfg.episode_length)
        return state.replace(data=data, t=t, stage=stage, lid_held=lid_held | state.lid_held,
                             hold=hold, success=success, failed=failed, done=done)
