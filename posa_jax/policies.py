"""Policies as the evaluation loop sees them: batched, pure, with their own state.

Contract (B envs, A = 17): ``init(params, rng, env_states, tokens) -> pstate`` and
``act(params, pstate, env_states, t, rng) -> (pstate, actions [B, A], info)`` where ``t`` is
the (unbatched) control step. ``params`` is an argument, not a closure, so one compiled
rollout serves every checkpoint of the same architecture.

- ``LearnedPolicy``: a PosA policy. Every ``replan_every`` steps it observes (renders both
  cameras), samples a 30-step chunk and executes its first ``replan_every`` actions (receding
  horizon). Default 10 of 30: at 20 Hz the policy re-looks every 0.5 s, which corrects drift
  from the open-loop part of the chunk while calling the network 3x less than every-5; chunk
  execution without replanning (30 of 30) made contact-rich grasps brittle in openpi/ACT-style
  systems. The anchor maps of the last replan are kept in the state (for videos).
  Chunks come back as absolute commands through ``actions.Codec`` (the loader's codec), with
  the gripper command thresholded at 0.5. In ``ee`` mode a command is a TCP position, a
  top-down yaw and the gripper, turned into joint targets at each executed step by one damped
  least-squares IK step from the state of that step (the expert's controller). With
  ``config.model.oracle`` the policy is given the target's true grasp point (privileged).
  ``prefix_steps`` = p > 0: each new chunk is sampled with its first p actions pulled onto
  the previous chunk's not yet executed ones (inpainting, ``flow.euler_sample``), re-expressed
  relative to the new observation, with the weights of ``prefix_weights``: the policy keeps
  to what it had planned for the next steps (a grasp already begun stays closed) and the
  network fills in the rest to agree with it, as real-time chunking does for flow policies;
  p <= chunk - replan_every (-1, the evaluation default: all of those). ``exp`` weights fall
  from 1 to 0 over the p steps (that method's schedule); ``hard`` pins all p, which leaves a
  jump where the pinned part ends (jerkier rollouts on the CPU policies,
  ``experiments/results/inpaint_cpu.json``).
- ``ExpertPolicy``: the scripted expert through the same path (a harness check).
- ``RandomPolicy``: uniform joint targets and gripper commands (must score 0).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from posa_jax import actions as actions_lib
from posa_jax.data import stats as stats_lib
from posa_jax.models import policy as policy_lib
from posa_jax.sim import assets
from posa_jax.sim.expert import Expert, topdown_rot


def observe_batch(env, env_states) -> dict:
    obs = jax.vmap(env.observe)(env_states)
    obs["images"] = jnp.stack([obs["head_image"], obs["wrist_image"]], axis=1)
    return obs


def decode_chunk(acts, state, stats: dict, relative: bool, chunk_steps: bool = False):
    """The network's normalised joint chunk [..., T, 17] -> the raw actions the env executes
    (``actions.Codec`` in joint mode; kept for callers that predate it)."""
    return actions_lib.Codec("joint", stats, acts.shape[-2], relative, chunk_steps).decode(
        acts, state)


def encode_chunk(raw, state, stats: dict, relative: bool, chunk_steps: bool = False):
    """Inverse of ``decode_chunk``."""
    return actions_lib.Codec("joint", stats, raw.shape[-2], relative, chunk_steps).encode(
        raw, state)


PREFIX_SCHEDULES = ("exp", "linear", "hard")


def prefix_weights(schedule: str, steps: int, chunk: int) -> np.ndarray:
    """Inpainting weights [chunk] for the first ``steps`` actions of a new chunk: ``hard`` 1;
    ``linear`` 1 - i / steps; ``exp`` c (e^c - 1) / (e - 1) with c = (steps - i) / (steps + 1)
    (real-time chunking's schedule with no inference delay); 0 from ``steps`` on."""
    if schedule not in PREFIX_SCHEDULES:
        raise ValueError(f"unknown prefix schedule {schedule!r}; valid: "
                         f"{', '.join(PREFIX_SCHEDULES)}")
    i = np.arange(chunk, dtype=np.float64)
    if schedule == "hard":
        w = np.ones(chunk)
    elif schedule == "linear":
        w = 1.0 - i / max(steps, 1)
    else:
        c = (steps - i) / (steps + 1.0)
        w = c * np.expm1(c) / np.expm1(1.0)
    return np.where(i < steps, w, 0.0).astype(np.float32)


class LearnedPolicy:
    def __init__(self, env, model: policy_lib.PosAPolicy, stats: dict, replan_every: int = 10,
                 flow_steps: int | None = None, prefix_steps: int = 0,
                 prefix_schedule: str = "exp"):
        chunk = model.config.model.chunk
        if not 1 <= replan_every <= chunk:
            raise ValueError(f"replan_every={replan_every} must be in [1, chunk={chunk}]")
        if prefix_steps == -1:
            prefix_steps = chunk - replan_every
        if not 0 <= prefix_steps <= chunk - replan_every:
            raise ValueError(f"prefix_steps={prefix_steps} must be in [0, chunk - replan_every"
                             f" = {chunk - replan_every}] (or -1 for all of them): only that "
                             "many actions of the previous chunk are left when the next one "
                             "is sampled")
        self.codec = actions_lib.Codec.for_model(model.config.model, stats,
                                                 "the checkpoint's statistics")
        self.ee = self.codec.mode == "ee"
        self.oracle = bool(model.config.model.oracle)
        self.grasp_head = bool(model.config.model.grasp_head)
        self.expert = Expert(env)  # its IK executes ee commands; its grasp pose feeds the oracle
        self.env, self.model, self.stats = env, model, stats
        self.k, self.flow_steps = int(replan_every), flow_steps
        self.prefix, self.schedule = int(prefix_steps), prefix_schedule
        self.weights = jnp.asarray(prefix_weights(prefix_schedule, self.prefix, chunk))
        self.name = "posa"
        self.blank_images = False  # the image-blanked check: every camera image a flat grey

    def chunk(self, params, obs: dict, tokens, rng, known=None, weights=None, grasp=None):
        """obs from ``observe_batch`` -> (commands [B, T, W] (``actions.Codec``: 17-D actions,
        or ee commands), anchor maps [B, Q, C, N]). ``known`` commands [B, T, W] with
        ``weights`` [B, T, 1]: inpainted (class doc). ``grasp`` [B, 5]: the oracle's input."""
        state = stats_lib.normalize(obs["state"], self.stats, "state")
        images = jnp.full_like(obs["images"], 128) if self.blank_images else obs["images"]
        inputs = dict(images=images, tokens=tokens, state=state)
        if "cam_K" in obs:  # the cameras (keypoints_3d lifts the keypoints with them)
            inputs.update(cam_K=obs["cam_K"], cam_pose=obs["cam_pose"])
        if self.oracle:
            inputs["grasp_pose"] = grasp
        if self.grasp_head:  # the TCP's yaw, read by the grasp head
            inputs["hand_yaw"] = actions_lib.ee_reference(obs["state"])[1]
        if known is not None:
            known = self.codec.encode(known, obs["state"])
        acts, enc = policy_lib.sample_actions(self.model, params, inputs, rng, self.flow_steps,
                                              return_encoding=True, known=known,
                                              weights=weights)
        maps = jax.nn.sigmoid(enc["anchor_logits"])
        return self.codec.decode(acts, obs["state"]), maps

    def init(self, params, rng, env_states, tokens):
        b = tokens.shape[0]
        m = self.model.config.model
        q = 2 if self.model.config.loss.use_end_branch else 1
        gh = m.image_size // m.clip_vision.patch_size
        point, yaw = jax.vmap(self.expert.grasp_pose)(env_states)
        grasp = jnp.concatenate([point, jnp.cos(2 * yaw)[:, None], jnp.sin(2 * yaw)[:, None]], -1)
        return dict(tokens=tokens, chunk=jnp.zeros((b, m.chunk, self.codec.width), jnp.float32),
                    maps=jnp.zeros((b, q, m.num_cameras, gh * gh), jnp.float32),
                    grasp=grasp.astype(jnp.float32))

    def execute(self, command, env_states):
        """Commands [B, W] -> 17-D actions [B, 17]: as they are in joint mode; in ee mode
        [TCP position, rot6d of the top-down yaw, one DLS IK step from the current state
        toward that pose (``sim.expert.Expert.ik``), gripper]."""
        if not self.ee:
            return command

        def one(cmd, st):
            R = topdown_rot(cmd[3])
            q = self.expert.ik(st.data, cmd[:3], R)
            return jnp.concatenate([cmd[:3], actions_lib.rot6d_of_yaw(cmd[3]), q, cmd[4:5]])

        return jax.vmap(one)(command, env_states).astype(jnp.float32)

    def committed(self, chunk, t):
        """The previous chunk's actions from step t on, as a full-length known chunk
        (padded with its last action) and weights [B, T, 1]: ``prefix_weights`` after the
        first chunk (t > 0), else 0."""
        b, h, _ = chunk.shape
        idx = jnp.minimum(jnp.arange(h) + self.k, h - 1)
        w = self.weights * (t > 0)
        return chunk[:, idx], jnp.broadcast_to(w[None, :, None], (b, h, 1))

    def act(self, params, pstate, env_states, t, rng):
        def replan(_):
            known, weights = self.committed(pstate["chunk"], t) if self.prefix else (None, None)
            acts, maps = self.chunk(params, observe_batch(self.env, env_states),
                                    pstate["tokens"], rng, known, weights, pstate["grasp"])
            return acts.astype(jnp.float32), maps.astype(jnp.float32)

        chunk, maps = jax.lax.cond(t % self.k == 0, replan,
                                   lambda _: (pstate["chunk"], pstate["maps"]), None)
        pstate = dict(pstate, chunk=chunk, maps=maps)
        return pstate, self.execute(chunk[:, t % self.k], env_states), {"maps": maps,
                                                                         "plan": chunk}


class ExpertPolicy:
    def __init__(self, env):
        self.env, self.expert, self.name = env, Expert(env), "expert"

    def init(self, params, rng, env_states, tokens):
        keys = jax.random.split(rng, tokens.shape[0])
        return jax.vmap(self.expert.init)(keys, env_states)

    def act(self, params, pstate, env_states, t, rng):
        acts, pstate = jax.vmap(self.expert.act)(pstate, env_states)
        return pstate, acts, {}


class RandomPolicy:
    def __init__(self, env):
        self.env, self.name = env, "random"
        lo, hi = np.asarray(assets.ARM_RANGE, np.float32).T
        self.lo, self.hi = jnp.asarray(lo), jnp.asarray(hi)

    def init(self, params, rng, env_states, tokens):
        return {}

    def act(self, params, pstate, env_states, t, rng):
        b = env_states.t.shape[0]
        kq, kg = jax.random.split(rng)
        q = jax.random.uniform(kq, (b, 7), jnp.float32, self.lo, self.hi)
        g = jax.random.bernoulli(kg, 0.5, (b, 1)).astype(jnp.float32)
        ee = jnp.zeros((b, 9), jnp.float32)
        return pstate, jnp.concatenate([ee, q, g], axis=1), {}
