"""Why does a policy fail closed loop? Offline chunk quality on demo frames and closed-loop motion.

    python -m posa_jax.diagnose --checkpoint runs/grasp --data-dir runs/data \
        [--split val] [--episodes 5] [--scenes 4] [--out experiments/results/diagnose.json]

Offline, for frames t = 0, 15, 30, ... of the first ``--episodes`` episodes of a split: the sampled
30-step chunk against the demo's actions (mean |error| of the joint targets, rad, with
``--samples`` noise draws), the spread between draws, and the step-to-step change of the joint
targets inside the chunk against the demo's own (jitter); ``task_space``: how far the chunk's
end-effector channel and the TCP of its joint targets land from the demo's (mm). Closed loop, on
``--scenes`` basic evaluation scenes per trained object: end-effector travel per control step
(median over the episode) and the closest approach to the grasp point. The same numbers for the
scripted expert are the reference. ``--demo-scenes`` also rolls out in the split's own scenes,
rebuilt from the demos' metadata (with ``--split train``: can it redo what it was trained on?), and
says how far the end effector strays from the demo's path (and checks that the first image
matches). Anchor maps on the same demo frames (``anchors``): for the task and the end-effector map,
how far the predicted map's peak lies from the supervised target's peak (in patches), how often it
is within 1.5 patches, the map's value at the target peak against its mean, and the mean of the
combined map that multiplies the DINOv2 tokens (near 0: the flow transformer sees almost no visual
features). Whether the chunk reads the cameras at all (``image_dependence``): the same frame's
chunk with another episode's images; whether the first chunk of an episode beats the mean of the
other episodes' first chunks (``start_chunk``: at t = 0 only the cameras tell the episodes apart).
The gripper: offline, how many steps late each chunk puts the close command near the demo's
(``gripper_timing``); closed loop, how many episodes close, grasp (fingers stopped by the object)
and open again after grasping, and whether those reopenings come with a new chunk (``gripper``),
and in the demos' scenes how high the first close came against the demo's (``close_height``).
Writes JSON (with provenance). The closed-loop functions live in ``posa_jax.closed_loop_checks``;
``--prefix-steps`` / ``--prefix-schedule`` set the policy's chunk inpainting
(``policies.LearnedPolicy``) and ``--draws`` rolls each scene out with several flow-noise draws;
``--closed-loop-only`` skips the checks on demo frames (to compare such settings on one
checkpoint). ``--demo-condition`` / ``--new-distractors`` change the demos' scenes and keep the
target where the demo had it: robustness measured where a small policy succeeds at all.
"""

from __future__ import annotations

import argparse
import functools
import json
import os

import posa_jax  # noqa: F401  (XLA CPU flag before jax)

import jax
import jax.numpy as jnp
import numpy as np

from posa_jax import actions as actions_lib
from posa_jax import anchors as anchors_lib
from posa_jax import loading
from posa_jax import policies
from posa_jax.data import windows
from posa_jax.jit import nn_jit
from posa_jax.models.policy import combine_maps
from posa_jax.data import rlds
from posa_jax.provenance import provenance
from posa_jax.sim import expert as expert_lib, grasp_trials, scene as scene_lib
from posa_jax.sim.env import GraspEnv
from posa_jax.closed_loop_checks import (close_heights, closed_loop,  # noqa: F401
                                         demo_hold_opening, demo_trials, gripper_events,
                                         post_grasp_plans, tcp_height_fn, tcp_position_fn)

JOINTS = slice(9, 16)  # joint targets in the 17-D action


def chunk_fn(pol, params):
    """One compiled ``pol.chunk`` (chunk and anchor maps) shared by the offline checks."""
    return nn_jit(lambda o, t, r: pol.chunk(params, o, t, r))




def frame_obs(ep, t: int, state_of=None) -> dict:
    """The policy's observation (batch of 1) at step t of a decoded episode: head and wrist
    images [1, 2, H, W, 3] and the state [1, S] (of episode ``state_of`` when given)."""
    obs = dict(images=jnp.asarray(np.stack([ep["head_image"][t], ep["wrist_image"][t]])[None]),
               state=jnp.asarray((ep if state_of is None else state_of)["state"][t][None]))
    if "cam_K" in ep:  # the cameras, for policies that lift their keypoints with them
        obs.update(cam_K=jnp.asarray(ep["cam_K"][t][None]),
                   cam_pose=jnp.asarray(ep["cam_pose"][t][None]))
    return obs


def joint_motion(chunk, ep, t: int) -> np.ndarray:
    """Joint targets [30, 7] of an absolute chunk [30, 17], relative to episode ep's state at t."""
    return actions_lib.to_relative(np.asarray(chunk, np.float32),
                                   np.asarray(ep["state"][t], np.float32))[:, JOINTS]


def ee_motion(command, ep, t: int) -> np.ndarray:
    """TCP position commands [30, 3] of an ee chunk [30, 5] (``actions.Codec`` ee mode),
    relative to episode ep's TCP at t (metres)."""
    return actions_lib.ee_to_relative(np.asarray(command, np.float32),
                                      np.asarray(ep["state"][t], np.float32))[:, :3]


def motion_of(pol):
    """(motion, command_of) for ``start_chunk`` in the policy's action mode: joint targets
    (rad) or TCP position commands (m), and how a demo's actions become the policy's
    commands."""
    if pol.codec.mode == "ee":
        return ee_motion, actions_lib.ee_command
    return joint_motion, lambda a: a


def demo_frame_draws(fn, tok, episodes, samples: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(demo actions [30, 17], sampled chunks [samples, 30, 17]) at frames t = 0, 15, ... of
    each episode (full 30-step demo chunks; draw i with key i), shared by ``offline`` and
    ``task_space``."""
    out = []
    for ep in episodes:
        tokens = jnp.asarray(tok([ep["language_instruction"]]))
        for t in range(0, len(ep["action"]) - 29, 15):
            obs = frame_obs(ep, t)
            draws = np.stack([np.asarray(fn(obs, tokens, jax.random.PRNGKey(i))[0])[0]
                              for i in range(samples)])
            out.append((np.asarray(ep["action"][t:t + 30]), draws))
    return out


def offline(frames) -> dict:
    """Joint-target error, spread and jitter of ``demo_frame_draws``'s chunks (rad)."""
    err, spread, jit, demo_jit = [], [], [], []
    for demo, draws in frames:
        demo, draws = demo[:, JOINTS], draws[..., JOINTS]
        err.append(np.abs(draws - demo).mean())
        spread.append(draws.std(0).mean())
        jit.append(np.abs(np.diff(draws, axis=1)).mean())
        demo_jit.append(np.abs(np.diff(demo, axis=0)).mean())
    return dict(frames=len(err), joint_error_rad=float(np.mean(err)),
                spread_between_draws_rad=float(np.mean(spread)),
                joint_change_per_step_rad=float(np.mean(jit)),
                demo_joint_change_per_step_rad=float(np.mean(demo_jit)))


def task_space(frames, tcp_position) -> dict:
    """How well the chunks of ``demo_frame_draws`` place the TCP, read two ways: the chunk's
    end-effector position channel (action[0:3]) against the demo's, and the TCP of its joint
    targets (what the sim executes; ``tcp_position``: joints [N, 7] -> [N, 3]) against the TCP
    of the demo's joint targets. Mean |error| over the 30 steps and the draws, mm, as a 3-D
    distance and in height alone; ``demo_channel_vs_joints_mm``: the demo's own channel
    against its joint targets' TCP (the expert's inverse kinematics). A channel error well
    below the joint one means executing the channel would place the hand better."""
    chan, fk, chan_z, fk_z, demo_gap = [], [], [], [], []
    for demo, draws in frames:
        demo = demo.astype(np.float64)
        demo_fk = tcp_position(demo[:, JOINTS])
        demo_gap.append(np.linalg.norm(demo[:, :3] - demo_fk, axis=-1).mean())
        for draw in draws:
            d_chan = draw[:, :3] - demo[:, :3]
            d_fk = tcp_position(draw[:, JOINTS]) - demo_fk
            chan.append(np.linalg.norm(d_chan, axis=-1).mean())
            fk.append(np.linalg.norm(d_fk, axis=-1).mean())
            chan_z.append(np.abs(d_chan[:, 2]).mean())
            fk_z.append(np.abs(d_fk[:, 2]).mean())
    mm = lambda v: 1e3 * float(np.mean(v))  # noqa: E731
    return dict(frames=len(demo_gap), channel_error_mm=mm(chan), joints_error_mm=mm(fk),
                channel_height_error_mm=mm(chan_z), joints_height_error_mm=mm(fk_z),
                demo_channel_vs_joints_mm=mm(demo_gap))


def image_dependence(fn, tok, episodes) -> dict:
    """Does the chunk depend on the cameras? At frames t = 0, 15, ... of episode i, the chunk (one
    fixed noise draw) with its own images against the chunk with episode i+1's images at the same
    t, same state and instruction (mean |change| of the joint targets, rad). The scale is how much
    the two demos' motions differ at t (each chunk relative to its own state): a policy that reads
    the object's place from the images changes its chunk by about that much; a blind one by ~0."""
    swap, demo_diff = [], []
    for a, b in zip(episodes, episodes[1:]):
        tokens = jnp.asarray(tok([a["language_instruction"]]))
        for t in range(0, min(len(a["action"]), len(b["action"])) - 29, 15):
            chunks = [np.asarray(fn(frame_obs(ep, t, state_of=a), tokens,
                                    jax.random.PRNGKey(0))[0])[0] for ep in (a, b)]
            swap.append(np.abs(chunks[0][:, JOINTS] - chunks[1][:, JOINTS]).mean())
            motion = [joint_motion(ep["action"][t:t + 30], ep, t) for ep in (a, b)]
            demo_diff.append(np.abs(motion[0] - motion[1]).mean())
    if not swap:
        return dict(frames=0)
    change, scale = float(np.mean(swap)), float(np.mean(demo_diff))
    return dict(frames=len(swap), image_swap_change_rad=change,
                demo_motion_difference_rad=scale, ratio=change / max(scale, 1e-9))


def start_chunk(fn, tok, episodes, resampled=None, motion=joint_motion,
                command_of=lambda a: a) -> dict:
    """Does the first chunk of an episode know where the object is? At t = 0 every episode starts
    near the same home pose, so only the cameras tell the episodes apart. The policy's chunk
    (one noise draw) against the demo's, relative to the state (mean |error| of the joint
    targets, rad), beside two blind references: the mean of the other episodes' first chunks
    (leave one out), and another episode's first chunk (the mean over pairs: a sampler that
    ignores the scene). Per chunk step 0, 9, 29 too.

    The expert draws its speeds, heights and jitter per episode, so even a policy that knows the
    scene cannot match the demo exactly. ``resampled`` [D, E, 30, 7]: the expert's own first
    chunks in the same scenes with other expert keys (``expert_first_chunks``) give that floor:
    ``expert_resampled_error_rad``, and ``scene_use`` = (other episode - policy) / (other
    episode - expert resampled): 1 reads the scene as well as the expert, 0 is blind.
    ``motion`` / ``command_of`` (``motion_of``): in ee mode the errors are of the TCP position
    commands (m) instead of the joint targets (the names keep ``_rad``)."""
    if len(episodes) < 2:
        return dict(episodes=len(episodes))
    rel = np.stack([motion(command_of(np.asarray(ep["action"][:30])), ep, 0)
                    for ep in episodes])                                   # [E, 30, D]
    pol = []
    for ep in episodes:
        tokens = jnp.asarray(tok([ep["language_instruction"]]))
        chunk = np.asarray(fn(frame_obs(ep, 0), tokens, jax.random.PRNGKey(0))[0])[0]
        pol.append(motion(chunk, ep, 0))
    pol = np.stack(pol)
    n = len(rel)
    loo = (rel.sum(0, keepdims=True) - rel) / (n - 1)
    e_pol, e_ref = np.abs(pol - rel).mean((0, 2)), np.abs(loo - rel).mean((0, 2))
    pairs = np.abs(rel[:, None] - rel[None]).mean(-1)                      # [E, E, 30]
    e_other = pairs.sum((0, 1)) / (n * (n - 1))                            # the diagonal is 0
    out = dict(episodes=n, policy_error_rad=float(e_pol.mean()),
               mean_of_others_error_rad=float(e_ref.mean()),
               ratio=float(e_pol.mean() / max(e_ref.mean(), 1e-9)),
               other_episode_error_rad=float(e_other.mean()),
               policy_error_at_steps={str(k): float(e_pol[k]) for k in (0, 9, 29)},
               mean_of_others_error_at_steps={str(k): float(e_ref[k]) for k in (0, 9, 29)})
    if resampled is not None:
        floor = float(np.abs(np.asarray(resampled) - rel[None]).mean())
        out.update(expert_resampled_error_rad=floor, expert_draws=int(len(resampled)),
                   scene_use=float((e_other.mean() - e_pol.mean())
                                   / max(e_other.mean() - floor, 1e-9)))
    return out


def expert_first_chunks(env, episodes, draws: int, steps: int = 30, motion=joint_motion,
                        command_of=lambda a: a) -> np.ndarray:
    """The scripted expert's first ``steps`` joint targets in each demo's own scene and start
    state (``demo_trials``), relative to that state, with ``draws`` expert keys other than the
    demo's: [draws, E, steps, 7]. Their spread around the demo's is what the expert's own
    per-episode randomness leaves unpredictable."""
    scenes, k_env, _ = demo_trials(env, episodes)
    rollout = jax.jit(expert_lib.make_rollout(env, expert_lib.Expert(env), steps,
                                              with_obs=False))
    out = []
    for d in range(draws):
        k_exp = jax.vmap(lambda k: jax.random.fold_in(k, 1000 + d))(k_env)
        acts = np.asarray(rollout(k_env, k_exp, scenes)[1]["action"])      # [steps, E, 17]
        out.append([motion(command_of(acts[:, e]), ep, 0) for e, ep in enumerate(episodes)])
    return np.asarray(out, np.float32)


def anchor_scores(pred: np.ndarray, target: np.ndarray, valid: np.ndarray) -> dict:
    """pred, target [F, C, gh, gw] maps in [0, 1], valid [F, C] bool -> peak error (patches,
    mean), hit rate (peak within 1.5 patches), mean predicted value at the target's peak and
    over the whole map, over the valid (frame, camera) pairs."""
    f, c, gh, gw = pred.shape
    p, t = pred.reshape(f * c, -1), target.reshape(f * c, -1)
    keep = np.asarray(valid, bool).reshape(-1)
    if not keep.any():
        return dict(pairs=0)
    p, t = p[keep], t[keep]
    pi, ti = p.argmax(-1), t.argmax(-1)
    err = np.hypot(pi // gw - ti // gw, pi % gw - ti % gw)
    return dict(pairs=int(keep.sum()), peak_error_patches=float(err.mean()),
                hit_rate=float((err <= 1.5).mean()),
                value_at_target=float(p[np.arange(len(ti)), ti].mean()),
                map_mean=float(p.mean()))


def anchor_quality(pol, fn, tok, episodes, refine: str) -> dict:
    """The policy's anchor maps on demo frames t = 0, 15, 30, ... against their targets."""
    m = pol.model.config.model
    grid = (m.image_size // m.clip_vision.patch_size,) * 2
    hw = (m.image_size, m.image_size)
    preds, targs, refine_means = {"task": [], "end": []}, {"task": [], "end": []}, []
    valid = {"task": [], "end": []}
    for ep in episodes:
        tokens = jnp.asarray(tok([ep["language_instruction"]]))
        event = windows.next_event_index(np.asarray(ep["gripper_closed"]))
        ee = np.asarray(ep["ee_pos"], np.float32)
        for t in range(0, len(ep["action"]), 15):
            obs = frame_obs(ep, t)
            maps = np.asarray(fn(obs, tokens, jax.random.PRNGKey(0))[1])[0]   # [Q, C, N]
            refine_means.append(float(np.asarray(combine_maps(maps[None], refine)).mean()))
            tgt = anchors_lib.anchor_targets(
                ee[t][None], ee[max(int(event[t]), 0)][None], np.array([event[t] >= 0]),
                np.asarray(ep["cam_K"][t])[None], np.asarray(ep["cam_pose"][t])[None], hw, grid)
            for q, name in enumerate(("task", "end")[:maps.shape[0]]):
                preds[name].append(maps[q].reshape(maps.shape[1], *grid))
                targs[name].append(np.asarray(tgt[name])[0])
                valid[name].append(np.asarray(tgt[f"{name}_valid"])[0])
    out = {name: anchor_scores(np.stack(preds[name]), np.stack(targs[name]),
                               np.stack(valid[name])) for name in preds if preds[name]}
    out["refine_weight_mean"] = float(np.mean(refine_means))
    out["refine"] = refine
    return out


@functools.lru_cache(maxsize=None)
def first_images(env):
    """jit fn(env keys [B], scenes [B]) -> the images [B, 2, H, W, 3] right after reset."""
    return jax.jit(lambda k, s: policies.observe_batch(env, jax.vmap(env.reset)(k, s))["images"])


def first_frame_anchors(env, pol, fn, tok, trials, episodes) -> dict:
    """``anchor_quality`` on the first image of a rollout from each of ``trials`` (the
    episodes' own scenes, maybe changed: ``demo_trials``) against the demo's targets at t = 0,
    which hold while the target stays where the demo had it (the grasp point, the home pose):
    does the task map still find the target among new distractors or in another look?"""
    scenes, keys = trials[:2]
    imgs = np.asarray(first_images(env)(keys, scenes))   # [B, 2, H, W, 3]
    firsts = [dict(ep, head_image=imgs[b, :1], wrist_image=imgs[b, 1:], action=ep["action"][:1])
              for b, ep in enumerate(episodes)]
    return anchor_quality(pol, fn, tok, firsts, pol.model.config.model.refine)


def gripper_timing(fn, tok, episodes, offsets=(-12, -6, -3, 0, 3, 8, 16),
                   tcp_height=None) -> dict:
    """Offline, at frames ``offsets`` steps from each demo's first close command c: the
    sampled chunk's first closed step minus the demo's (steps; positive: the policy closes
    later; a chunk with no close counts as 30), and after c whether the chunk starts closed.
    A receding-horizon policy that executes ``replan`` steps of each chunk never closes while
    every new chunk puts the close at or past ``replan``. With ``tcp_height`` (joints [N, 7]
    -> TCP height [N], ``closed_loop_checks.tcp_height_fn``), after c also how far the chunk's
    last joint targets would raise the TCP above its height at the frame, and how far the
    demo's own target that many steps on does (m, means: does the policy plan the lift?)."""
    late, starts_closed = {o: [] for o in offsets if o <= 0}, {o: [] for o in offsets if o > 0}
    rise, demo_rise = {o: [] for o in starts_closed}, {o: [] for o in starts_closed}
    for e, ep in enumerate(episodes):
        g = np.asarray(ep["action"])[:, -1] > 0.5
        if not g.any():
            continue
        c = int(np.argmax(g))
        for o in offsets:
            t = c + o
            if not 0 <= t < len(g):
                continue
            acts, _ = fn(frame_obs(ep, t), tok([ep["language_instruction"]]),
                         jax.random.PRNGKey(1000 * e + t))
            pg = np.asarray(acts)[0, :, -1] > 0.5
            if o <= 0:
                late[o].append((int(np.argmax(pg)) if pg.any() else len(pg)) - (c - t))
            else:
                starts_closed[o].append(bool(pg[0]))
                if tcp_height is not None:
                    z, act = float(ep["ee_pos"][t][2]), np.asarray(ep["action"])
                    rise[o].append(float(tcp_height(np.asarray(acts)[0, -1:, JOINTS])[0]) - z)
                    k = min(t + len(pg) - 1, len(act) - 1)
                    demo_rise[o].append(float(tcp_height(act[k:k + 1, JOINTS])[0]) - z)
    out = dict(close_step_late_by={str(o): float(np.mean(v)) for o, v in late.items() if v},
               starts_closed_after_close={str(o): float(np.mean(v))
                                          for o, v in starts_closed.items() if v})
    if tcp_height is not None:
        out["planned_rise_after_close_m"] = {str(o): float(np.mean(v))
                                             for o, v in rise.items() if v}
        out["demo_rise_after_close_m"] = {str(o): float(np.mean(v))
                                          for o, v in demo_rise.items() if v}
    return out


def offline_checks(env, fn, pol, cfg, tok, eps, samples: int, expert_draws: int) -> dict:
    """The checks on demo frames (module docstring), printed as they finish."""
    out = {}
    motion, command_of = motion_of(pol)
    joint = pol.codec.mode == "joint"  # the joint-target checks read a 17-D chunk
    frames = demo_frame_draws(fn, tok, eps, samples) if joint else []
    for name, run in (
            ("offline", lambda: offline(frames)),
            ("task_space", lambda: task_space(frames, tcp_position_fn(env.cfg.num_slots))),
            ("anchors", lambda: anchor_quality(pol, fn, tok, eps, cfg.model.refine)),
            ("image_dependence", lambda: image_dependence(fn, tok, eps)),
            ("gripper_timing", lambda: gripper_timing(
                fn, tok, eps, tcp_height=tcp_height_fn(env.cfg.num_slots)))):
        if not joint and name in ("offline", "task_space", "image_dependence",
                                  "gripper_timing"):
            continue
        out[name] = run()
        print(json.dumps(out[name]), flush=True)
    resampled = expert_first_chunks(env, eps, expert_draws, motion=motion,
                                    command_of=command_of) if expert_draws > 0 and \
        len(eps) > 1 else None
    out["start_chunk"] = start_chunk(fn, tok, eps, resampled, motion, command_of)
    print(json.dumps(out["start_chunk"]), flush=True)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data-dir", required=True)
    ap.add_argument("--data-name", default=None)
    ap.add_argument("--split", default="val")
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--samples", type=int, default=4)
    ap.add_argument("--scenes", type=int, default=4,
                    help="closed-loop evaluation scenes per object (0: none)")
    ap.add_argument("--no-expert", action="store_true", help="skip the expert's closed loop")
    ap.add_argument("--demo-scenes", action="store_true",
                    help="also roll out in the scenes of the --split episodes (train: the "
                         "scenes it was trained on)")
    ap.add_argument("--demo-condition", default=None, choices=scene_lib.CONDITIONS,
                    help="--demo-scenes under this condition (same target pose; its "
                         "appearance and distractor pool)")
    ap.add_argument("--new-distractors", type=int, default=0,
                    help="--demo-scenes with the distractors redrawn (k >= 1: the k-th "
                         "redraw; 0: the demos' own)")
    ap.add_argument("--replan-every", type=int, default=0,
                    help="control steps between chunks in closed loop (0: the config's)")
    ap.add_argument("--prefix-steps", type=int, default=None,
                    help="closed loop: actions of the previous chunk inpainted into the next "
                         "(default: the config's eval.prefix_steps)")
    ap.add_argument("--prefix-schedule", default=None, choices=policies.PREFIX_SCHEDULES,
                    help="their weights (default: the config's eval.prefix_schedule)")
    ap.add_argument("--draws", type=int, default=1,
                    help="closed-loop episodes per scene, each with its own flow noise")
    ap.add_argument("--expert-draws", type=int, default=0,
                    help="start_chunk's floor: the expert's first chunks in the demos' scenes "
                         "with this many other expert keys (0: none)")
    ap.add_argument("--flow-steps", type=int, default=0,
                    help="Euler steps of the flow sampler (0: the checkpoint's "
                         "config.loss.flow_steps)")
    ap.add_argument("--closed-loop-only", action="store_true",
                    help="skip the offline checks on demo frames (e.g. to compare closed-loop "
                         "settings of one checkpoint)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    if a.flow_steps < 0:
        ap.error(f"--flow-steps={a.flow_steps}: give a positive number of Euler steps, or 0 "
                 f"for the checkpoint's")
    if a.new_distractors < 0:
        ap.error(f"--new-distractors={a.new_distractors}: give k >= 1, or 0 for the demos' own")
    if (a.demo_condition or a.new_distractors) and not a.demo_scenes:
        ap.error("--demo-condition and --new-distractors change the demos' scenes: add "
                 "--demo-scenes")
    cfg, folder = loading.load_checkpoint(a.checkpoint)
    env = GraspEnv(loading.sim_of(cfg))
    replan = a.replan_every or int(cfg.eval.replan_every)
    steps, schedule = loading.prefix_of(cfg)
    prefix = (steps if a.prefix_steps is None else a.prefix_steps,
              a.prefix_schedule or schedule)
    pol, params, tok = loading.build_learned(cfg, folder, env, replan, prefix).parts()
    pol.flow_steps = a.flow_steps or None
    ds = rlds.load_dataset(a.data_dir, a.data_name or cfg.data.name, a.split)
    eps = [ds[i] for i in range(min(a.episodes, len(ds)))]
    targets = tuple(cfg.eval.objects) or None
    fn = chunk_fn(pol, params)
    out = dict(provenance(), checkpoint=os.path.basename(os.path.normpath(a.checkpoint)),
               relative_actions=bool(cfg.model.relative_actions),
               train_steps=int(cfg.train.num_steps), split=a.split, replan_every=replan,
               prefix_steps=pol.prefix, prefix_schedule=pol.schedule, draws=a.draws,
               flow_steps=a.flow_steps or int(cfg.loss.flow_steps))
    if not a.closed_loop_only:
        out.update(offline_checks(env, fn, pol, cfg, tok, eps, a.samples, a.expert_draws))
    if a.scenes > 0:
        trials = grasp_trials.make_trials(env, "basic", a.scenes, targets)
        out["closed_loop"] = closed_loop(env, pol, params, tok, trials, draws=a.draws)
    if a.demo_scenes:  # the demos' own scenes: can it redo what it was trained on?
        change = dict(condition=a.demo_condition, new_distractors=a.new_distractors or None)
        out["demo_scene_change"] = change
        trials = demo_trials(env, eps, **change)
        out["demo_scenes_closed_loop"] = closed_loop(env, pol, params, tok, trials, eps, a.draws)
        out["demo_scenes_anchors"] = first_frame_anchors(env, pol, fn, tok, trials, eps)
    if a.scenes > 0 and not a.no_expert:
        expert = loading.resolve_policy("expert", env, replan).policy
        out["expert_closed_loop"] = closed_loop(env, expert, None, tok, trials)
    print(json.dumps({k: out[k] for k in ("closed_loop", "demo_scenes_closed_loop",
                                          "expert_closed_loop")
                      if k in out}), flush=True)
    path = a.out or os.path.join(a.checkpoint, "diagnose.json")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump(out, f, indent=1)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
