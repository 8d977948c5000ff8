"""Recovery demos: the scripted expert taking over from states a learned policy reaches.

    python -m posa_jax.recovery --checkpoint runs/overfit --data-dir runs/data \\
        --draws 2 --out-name posa_sim_grasp_recovery

The demos show only the expert's own states: it aligns its yaw before it descends and never
regrasps, so a hand closed off the grasp yaw, or an arm a few cm off the demo's path, is a
state the policy has never seen an action for. Here the policy is rolled out closed loop in
the scenes of a split's demos (rebuilt from their metadata, ``generate.demo_scenes``), each
``--draws`` times with other flow noise. Each rollout *branches* once:

- at its first grasp (gripper command closed for 5 steps while the fingers stay more than 1 cm
  apart for the last 3: stopped by the object, as ``posa_jax/closed_loop_checks.py``
  counts it). The expert first tries to go on in LIFT with the hand closed; if that does not
  succeed (the object slips or was pinched at an edge) it starts over from APPROACH instead,
  which opens the hand, rises to the hover point, aligns and grasps again. So a grasp is
  labelled "lift" exactly when lifting from it works;
- else at ``timeout`` control steps (no grasp by then), from APPROACH;
- never if the episode ended before (the policy succeeded, diverged or knocked something).

The expert's continuation from the branch state (step counter reset, so it has a whole
episode) is recorded exactly as a demo (``data.rollout_episodes``: observations, the expert's
actions, cut at success; failed continuations are dropped) with the scene's metadata.
``write_augmented`` stores them beside the demos as a new dataset: split ``train`` = the
demos' train episodes + the recovery episodes (the statistics come from it), ``val`` = the
demos' val split, and ``demos`` = the demos' train episodes alone (their scenes rebuild from
the metadata: ``posa_jax.diagnose --split demos --demo-scenes``). Nothing of the source
dataset is changed. Each recovery episode's first frame is the branch state, not home.
``--control`` writes the same amount of plain expert data instead: the expert from the start
of each scene with other keys (``<name>_redo``), to tell recovery data from more data.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from posa_jax import loading
from posa_jax.data import generate, rlds
from posa_jax.data.rollout_episodes import episode_from_rollout
from posa_jax.sim import expert as expert_lib, objects, rollout as rollout_lib, scene as scene_lib
from posa_jax.sim.env import GraspEnv
from posa_jax.tokenizer import make_tokenizer

NONE, GRASP, TIMEOUT, START = 0, 1, 2, 3
KIND_NAMES = {NONE: "none", GRASP: "grasp", TIMEOUT: "timeout", START: "start"}


def make_branch_rollout(env: GraspEnv, policy, timeout: int, hold: float = 0.01):
    """fn(params, env_keys [B], scenes [B], tokens [B, L], rng) -> (branch EnvState [B] with its
    step counter and hold count reset, kind [B] int32 (NONE / GRASP / TIMEOUT), step [B] int32
    (control steps the policy ran before the branch, -1 for NONE)). The policy runs
    ``timeout`` steps (one scan): by then every env has branched or ended (module doc); jit
    the result."""
    if timeout < 1:
        raise ValueError(f"timeout={timeout} must be >= 1 control step")

    def track(memo, st, act, nst, info, t):
        br, kind, at, closed, held = memo
        opening = jax.vmap(lambda s: env.proprio(s.data)[0][7])(nst)
        closed = jnp.where(act[:, -1] > 0.5, closed + 1, 0)
        held = jnp.where(opening > hold, held + 1, 0)
        grasp = (closed >= 5) & (held >= 3)
        open_ = (kind == NONE) & (at < 0)          # not branched and not ended yet
        ended = open_ & st.done                    # ended before any branch: never
        fire = open_ & ~nst.done & (grasp | (t + 1 >= timeout))
        new_kind = jnp.where(grasp, GRASP, TIMEOUT).astype(jnp.int32)
        br = jax.tree.map(lambda a, b: jnp.where(
            fire.reshape((-1,) + (1,) * (a.ndim - 1)), b, a), br, nst)
        kind = jnp.where(fire, new_kind, kind)
        at = jnp.where(fire, t + 1, jnp.where(ended, -2, at))
        return (br, kind, at, closed, held), None

    def rollout(params, env_keys, scenes, tokens, rng):
        st = jax.vmap(env.reset)(env_keys, scenes)
        zi = jnp.zeros((tokens.shape[0],), jnp.int32)
        memo = (st, zi, zi - 1, zi, zi)
        _, _, memo, _ = rollout_lib.run_policy(env, policy, params, st, tokens, rng, timeout,
                                               track, memo)
        br, kind, at = memo[:3]
        br = br.replace(t=jnp.zeros_like(br.t), hold=jnp.zeros_like(br.hold))
        return br, kind, jnp.where(kind == NONE, -1, at)

    return rollout


def grasp_errors(env: GraspEnv, states):
    """How far the hand is from the expert's grasp: (TCP xy distance to the grasp point [B] m,
    TCP height above it [B] m, yaw error [B] rad, folded to [0, pi/2])."""
    expert = expert_lib.Expert(env)
    gp, gyaw = jax.vmap(expert.grasp_pose)(states)
    tcp = states.data.site_xpos[:, env.ids.tcp_site]
    hand = states.data.site_xmat[:, env.ids.tcp_site].reshape(-1, 3, 3)
    xy = jnp.linalg.norm(tcp[:, :2] - gp[:, :2], axis=-1)
    return xy, tcp[:, 2] - gp[:, 2], jax.vmap(expert_lib.yaw_gap)(expert_lib.tcp_yaw(hand), gyaw)


def collect(env: GraspEnv, policy, params, tokenizer, episodes, draws: int = 1,
            timeout: int = 100, seed: int = 0, progress: bool = True):
    """Recovery episodes for the scenes of ``episodes`` (demo dicts), ``draws`` policy rollouts
    each, in one batch: (kept episodes, summary dict with per-branch counts). ``policy`` None
    is the control: the expert from the start of each scene with other keys (branch
    ``start``), i.e. as many plain demos of the same scenes."""
    if draws < 1:
        raise ValueError(f"draws={draws} must be >= 1")
    steps = int(env.cfg.episode_length)
    if not 1 <= timeout < steps:
        raise ValueError(f"timeout={timeout} must be in [1, episode_length={steps})")
    trials = demo_scenes_of(env, episodes)
    scenes, keys = (jax.tree.map(lambda x: jnp.concatenate([x] * draws), v)
                    for v in trials[:2])
    metas = [ep["episode_metadata"] for ep in episodes] * draws
    tokens = jnp.asarray(tokenizer([objects.instruction(m["object"]) for m in metas]))
    t0 = time.time()
    if policy is None:
        states = jax.jit(jax.vmap(env.reset))(keys, scenes)
        kind = jnp.full((len(metas),), START, jnp.int32)
        at = jnp.zeros((len(metas),), jnp.int32)
    else:
        branch = jax.jit(make_branch_rollout(env, policy, timeout))
        states, kind, at = branch(params, keys, scenes, tokens, jax.random.PRNGKey(seed))
    xy, dz, yaw = (np.asarray(x) for x in jax.jit(lambda s: grasp_errors(env, s))(states))
    kind, at = np.asarray(kind), np.asarray(at)
    t_policy = time.time() - t0
    if progress:
        print(f"[recovery] {len(metas)} rollouts to branch in {t_policy:.0f} s: "
              + ", ".join(f"{KIND_NAMES[k]} {int((kind == k).sum())}" for k in KIND_NAMES),
              file=sys.stderr, flush=True)
    # one batch: every env from APPROACH, then the grasping ones again in LIFT
    grasped = np.flatnonzero(kind == GRASP)
    both = jax.tree.map(lambda x: jnp.concatenate([x, x[grasped]]), states)
    phase = np.concatenate([np.full(len(metas), expert_lib.APPROACH),
                            np.full(len(grasped), expert_lib.LIFT)]).astype(np.int32)
    ekeys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(seed + 1), i))(
        jnp.arange(len(metas)))
    ekeys = jnp.concatenate([ekeys, ekeys[grasped]])
    go_on = jax.jit(expert_lib.make_rollout_from(env, expert_lib.Expert(env), steps))
    _, traj = go_on(both, ekeys, jnp.asarray(phase))
    traj = jax.tree.map(np.asarray, traj)
    lift_of = {int(b): len(metas) + j for j, b in enumerate(grasped)}
    kept, rows = [], []
    for b, m in enumerate(metas):
        row = dict(object=m["object"], seed=int(m["seed"]), draw=b // len(episodes),
                   branch=KIND_NAMES[int(kind[b])], policy_steps=int(at[b]), takeover=None,
                   xy_error_m=float(xy[b]), z_error_m=float(dz[b]),
                   yaw_error_rad=float(yaw[b]), kept=False)
        tries = [] if kind[b] == NONE else (
            [(lift_of[b], "lift")] if b in lift_of else []) + [(b, "approach")]
        for col, how in tries:
            ep = episode_from_rollout(traj, col, m["object"], m["condition"],
                                               m["seed"], m["grid_cell"])
            if ep is not None:
                kept.append(ep)
                row.update(kept=True, takeover=how, steps=int(len(ep["action"])))
                break
        rows.append(row)
    lifted = sum(r["takeover"] == "lift" for r in rows)
    summary = dict(rollouts=len(metas), draws=draws, timeout=timeout,
                   branches={KIND_NAMES[k]: int((kind == k).sum()) for k in KIND_NAMES},
                   takeover_lift=int(lifted),
                   kept=len(kept), kept_steps=int(sum(len(e["action"]) for e in kept)),
                   seconds=time.time() - t0, policy_seconds=t_policy, episodes=rows)
    for name, sel in (("grasp", kind == GRASP), ("timeout", kind == TIMEOUT),
                      ("start", kind == START)):
        idx = np.flatnonzero(sel)
        summary[f"kept_after_{name}"] = int(sum(rows[i]["kept"] for i in idx))
    return kept, summary


def demo_scenes_of(env: GraspEnv, episodes):
    """(scenes [N], env keys [N]) that rebuild the demos' scenes (``generate.demo_scenes``, one
    call per condition present)."""
    metas = [ep["episode_metadata"] for ep in episodes]
    conds = sorted({m["condition"] for m in metas})
    if len(conds) != 1:
        raise ValueError(f"episodes of several conditions {conds}; collect one at a time")
    prior = scene_lib.make_prior(conds[0], num_slots=int(env.cfg.num_slots),
                                 disk_radius=float(env.cfg.disk_radius))
    scenes, keys, _ = generate.demo_scenes(
        prior, jnp.asarray([m["seed"] for m in metas], jnp.int32),
        jnp.asarray([objects.index_of(m["object"]) for m in metas], jnp.int32),
        jnp.asarray([m["grid_cell"] for m in metas], jnp.int32))
    return scenes, keys


def write_augmented(demos_train, demos_val, recovery, data_dir: str, name: str,
                    overwrite: bool = False) -> str:
    """A new dataset of splits train (demos + recovery), val (demos_val, if any) and demos
    (demos_train); returns its version folder (``rlds.write_episodes``)."""
    train = list(demos_train) + list(recovery)
    eps = train + list(demos_val) + list(demos_train)
    n_t, n_v = len(train), len(demos_val)
    splits = {"train": list(range(n_t)),
              "demos": list(range(n_t + n_v, len(eps)))}
    if n_v:
        splits["val"] = list(range(n_t, n_t + n_v))
    return rlds.write_episodes(eps, data_dir, name=name, splits=splits, overwrite=overwrite)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True, help="a training workdir or its export/")
    ap.add_argument("--data-dir", required=True, help="where the demos are")
    ap.add_argument("--data-name", default=None, help="default: the checkpoint's data.name")
    ap.add_argument("--split", default="train", help="whose scenes the policy is rolled out in")
    ap.add_argument("--draws", type=int, default=1, help="policy rollouts per scene")
    ap.add_argument("--timeout", type=int, default=100,
                    help="branch here when the policy has not grasped (control steps)")
    ap.add_argument("--replan-every", type=int, default=0, help="0: the config's")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--control", action="store_true",
                    help="the control: plain expert demos of the same scenes (other keys) "
                         "instead of takeovers from the policy's states")
    ap.add_argument("--out-dir", default=None, help="default: --data-dir")
    ap.add_argument("--out-name", default=None, help="default: <data-name>_recovery")
    ap.add_argument("--overwrite", action="store_true")
    ap.add_argument("--summary", default=None, help="JSON summary (default: beside the data)")
    a = ap.parse_args(argv)
    cfg, folder = loading.load_checkpoint(a.checkpoint)
    if "sim" not in cfg:
        raise SystemExit(f"{a.checkpoint}: its config has no sim section, so the world its "
                         "demos came from is unknown; train it with a config that has one")
    name = a.data_name or str(cfg.data.name)
    suffix = "redo" if a.control else "recovery"
    out_dir, out_name = a.out_dir or a.data_dir, a.out_name or f"{name}_{suffix}"
    try:
        rlds.check_writable(out_dir, out_name, overwrite=a.overwrite)
    except FileExistsError as err:  # before minutes of rollouts, not after
        raise SystemExit(f"{err} (--out-name / --overwrite)") from None
    src = rlds.load_dataset(a.data_dir, name, a.split)
    try:
        val = rlds.load_dataset(a.data_dir, name, "val")
    except ValueError:
        val = []
    env = GraspEnv(cfg.sim)
    loading.check_env_compatible(cfg, env, a.checkpoint)
    replan = a.replan_every or int(cfg.eval.replan_every)
    if a.control:  # the expert alone: no network to load
        pol, params, tok = None, None, make_tokenizer(cfg)
    else:
        r = loading.build_learned(cfg, folder, env, replan, loading.prefix_of(cfg))
        pol, params, tok = r.policy, r.params, r.tokenizer
    demos = [src[i] for i in range(len(src))]
    kept, summary = collect(env, pol, params, tok, demos, a.draws, a.timeout, a.seed)
    if not kept:
        raise SystemExit("no recovery episode succeeded; nothing written")
    path = write_augmented(demos, [val[i] for i in range(len(val))], kept, out_dir, out_name,
                           a.overwrite)
    summary.update(checkpoint=os.path.basename(os.path.normpath(a.checkpoint)),
                   source=f"{name}/{a.split}", demos=len(demos), written=path)
    out = a.summary or os.path.join(path, "recovery.json")
    with open(out, "w") as f:
        json.dump(summary, f, indent=1)
    print(f"[recovery] kept {len(kept)} of {summary['rollouts']} "
          f"({summary['kept_after_grasp']} after a grasp, {summary['kept_after_timeout']} "
          f"after the timeout, {summary['kept_after_start']} from the start); wrote {path} "
          f"(summary {out})")


if __name__ == "__main__":
    import posa_jax  # noqa: F401  (XLA CPU flag before the backend starts)
    main()
