"""Batched closed-loop evaluation in MJX across the paper's conditions.

    python -m posa_jax.evaluate --config configs/sim_grasp.py --checkpoint runs/grasp \
        [--checkpoint runs/baseline] [--conditions basic,unseen_lighting] [--trials 100] \
        [--output runs/eval]
    python -m posa_jax.evaluate --config configs/sim_tasks.py --checkpoint runs/tasks \
        --tasks box_long,place_side --trials 100        # stage table (posa_jax.task_eval)

``--checkpoint expert`` and ``--checkpoint random`` evaluate the scripted expert and a random
policy through the same path. For every (policy, condition) cell: ``trials`` episodes per target
object with seeds from the held-out evaluation range (``posa_jax.sim.scene.EVAL_SEEDS``, never
used by demo generation), one compiled rollout (``lax.scan`` over control steps, ``vmap`` over
envs; the policy replans every ``config.eval.replan_every`` steps), and the metrics: success
with a 95% Wilson interval, steps to success, end-effector path length, action reversals
(sign changes of the end-effector velocity per axis, 2 mm/step dead band), the distance from
the end effector to the target's grasp point over time, inference ms per action.
Checkpoints with the same architecture share one compiled rollout.
"""

from __future__ import annotations

import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from posa_jax import compile_cache, policies
from posa_jax.jit import nn_jit
from posa_jax.loading import prefix_of, resolve_policy
from posa_jax.provenance import provenance
from posa_jax.sim import objects, rollout as rollout_lib, scene as scene_lib
from posa_jax.sim.env import GraspEnv
from posa_jax.sim.expert import Expert, tcp_yaw, yaw_gap
from posa_jax.sim.grasp_trials import make_trials, video_trials
from posa_jax.stats import wilson

REVERSAL_DEADBAND = 0.002  # m per control step


def parse_conditions(text: str) -> list[str]:
    names = [c.strip() for c in text.split(",") if c.strip()]
    bad = [c for c in names if c not in scene_lib.CONDITIONS]
    if bad or not names:
        raise ValueError(f"unknown condition(s) {bad}; valid: {', '.join(scene_lib.CONDITIONS)}")
    return names


# ----------------------------------------------------------------------------- rollout
# what make_rollout records at every step without ``record_obs`` (the metrics read these)
TRAJ_KEYS = ("ee", "dist", "yaw_err", "grip", "opening", "success", "done", "failed")


def make_rollout(env: GraspEnv, policy, num_steps: int, record_obs: bool = False):
    """fn(params, env_keys [B], scenes [B], tokens [B, L], rng) -> traj dict of [T, B, ...]:
    ee [3], dist (to the grasp point), yaw_err (the hand's yaw from the expert's grasp yaw, rad,
    folded to [0, pi/2]), grip (the gripper command executed), opening (finger opening after
    the step, m), success, done, failed; with ``record_obs`` also the images the policy saw and
    its info (a learned policy's anchor maps and ``plan``, the chunk [30, 17] it executes)."""
    expert = Expert(env)

    def record(st, act, nst, info, t):
        prop, ee, _ = jax.vmap(lambda s: env.proprio(s.data))(nst)
        gp, gyaw = jax.vmap(expert.grasp_pose)(nst)
        hand = nst.data.site_xmat[:, env.ids.tcp_site].reshape(-1, 3, 3)
        rec = dict(ee=ee, dist=jnp.linalg.norm(ee - gp, axis=-1), grip=act[:, -1],
                   yaw_err=jax.vmap(yaw_gap)(tcp_yaw(hand), gyaw),
                   opening=prop[:, 7], success=nst.success, done=nst.done,
                   failed=nst.failed)
        if record_obs:
            rec.update(images=policies.observe_batch(env, st)["images"], **info)
        return rec

    def rollout(params, env_keys, scenes, tokens, rng):
        st = jax.vmap(env.reset)(env_keys, scenes)
        return rollout_lib.run_policy(env, policy, params, st, tokens, rng, num_steps,
                                      rollout_lib.record_with(record))[3]

    return rollout


def episode_metrics(traj: dict) -> dict[str, np.ndarray]:
    """Per-episode metrics from a host copy of ``traj`` ([T, B, ...])."""
    success = np.asarray(traj["success"])          # [T, B] latched
    done = np.asarray(traj["done"])
    ee = np.asarray(traj["ee"])                    # [T, B, 3]
    t_len = success.shape[0]
    ok = success[-1]
    first = np.where(ok, success.argmax(0) + 1, np.nan)
    ended = np.where(done.any(0), done.argmax(0) + 1, t_len)
    active = np.arange(t_len)[:, None] < ended[None]          # [T, B]
    step = np.linalg.norm(np.diff(ee, axis=0), axis=-1)        # [T-1, B]
    path = (step * active[1:]).sum(0)
    vel = np.diff(ee, axis=0)
    sign = np.where(np.abs(vel) > REVERSAL_DEADBAND, np.sign(vel), 0.0)
    rev = np.zeros(ee.shape[1])
    for b in range(ee.shape[1]):
        n = int(ended[b]) - 1
        for ax in range(3):
            s = sign[:n, b, ax]
            s = s[s != 0]
            rev[b] += np.count_nonzero(s[1:] != s[:-1])
    return dict(success=ok, steps_to_success=first, path_length=path, reversals=rev,
                failed=np.asarray(traj["failed"])[-1], dist=np.asarray(traj["dist"]),
                steps_run=ended)


def summarize(m: dict, infer_ms: float, seconds: float) -> dict:
    n, k = int(m["success"].size), int(m["success"].sum())
    lo, hi = wilson(k, n)
    d = m["dist"]
    mean = lambda x: float(np.nanmean(x)) if np.isfinite(x).any() else None  # noqa: E731
    per_object = {}
    if "objects" in m:
        names = np.asarray(m["objects"])
        for name in dict.fromkeys(names.tolist()):
            hit = np.asarray(m["success"])[names == name]
            per_object[name] = dict(successes=int(hit.sum()), trials=int(hit.size))
    return dict(trials=n, successes=k, success_rate=k / max(n, 1), ci95=[lo, hi],
                per_object=per_object,
                steps_to_success=mean(m["steps_to_success"]), path_length=mean(m["path_length"]),
                reversals=mean(m["reversals"]), diverged=int(m["failed"].sum()),
                inference_ms_per_action=infer_ms, seconds=seconds,
                distance_curve=dict(median=np.median(d, 1).tolist(),
                                    q25=np.quantile(d, 0.25, 1).tolist(),
                                    q75=np.quantile(d, 0.75, 1).tolist()))


# ----------------------------------------------------------------------------- sweep
def _take(tree, idx):
    return jax.tree.map(lambda x: x[idx], tree)


def _take_episodes(traj, idx):
    """Episodes ``idx`` of a [T, B, ...] trajectory."""
    return jax.tree.map(lambda x: x[:, idx], traj)


class Evaluator:
    """One env; compiled rollouts cached per policy architecture; fixed batch size."""

    def __init__(self, env: GraspEnv, num_steps: int, max_batch: int = 1024):
        self.env, self.num_steps, self.max_batch = env, int(num_steps), int(max_batch)
        self._compiled: dict = {}

    def rollout_for(self, key, policy, record_obs=False):
        k = (key, record_obs)
        if k not in self._compiled:
            self._compiled[k] = jax.jit(make_rollout(self.env, policy, self.num_steps,
                                                     record_obs))
        return self._compiled[k]

    def run(self, policy, arch_key, params, tokenizer, condition: str, trials: int, seed=0,
            targets=None, keep_frames=()):
        """(per-episode metrics, seconds). ``keep_frames``: episode indices whose images and
        policy info are recorded on the way (``metrics["frames"]``, the trajectories of those
        episodes alone, [T, len(keep_frames), ...]), so a video needs no rollout of its own."""
        scenes, env_keys, names, seeds = make_trials(self.env, condition, trials, targets)
        tokens = jnp.asarray(tokenizer([objects.instruction(n) for n in names]))
        n = len(names)
        bsz = min(self.max_batch, n) if self.max_batch else n
        keep_frames = [int(i) for i in keep_frames]
        fn = self.rollout_for(arch_key, policy, record_obs=bool(keep_frames))
        parts, frames, t0 = [], [], time.time()
        for start in range(0, n, bsz):
            idx = np.arange(start, start + bsz) % n  # pad the last batch by wrapping around
            traj = fn(params, _take(env_keys, idx), _take(scenes, idx), tokens[idx],
                      jax.random.PRNGKey(seed + start))
            keep = min(bsz, n - start)
            mine = [i - start for i in keep_frames if start <= i < start + keep]
            if mine:
                frames.append(jax.device_get(_take_episodes(traj, np.asarray(mine))))
            traj = jax.device_get({k: v for k, v in traj.items() if k in TRAJ_KEYS})
            parts.append(jax.tree.map(lambda x: x[:, :keep], traj))
        traj = jax.tree.map(lambda *xs: np.concatenate(xs, axis=1), *parts)
        metrics = episode_metrics(traj)
        metrics["objects"] = np.asarray(names)
        metrics["seeds"] = seeds
        if frames:
            metrics["frames"] = jax.tree.map(lambda *xs: np.concatenate(xs, axis=1), *frames)
        return metrics, time.time() - t0


def inference_ms(policy, params, env: GraspEnv, tokenizer, repeats: int = 10) -> float | None:
    """Median ms of one policy call (batch 1, observation already rendered). The call has no
    data-dependent control flow, so it is timed on zeros of the observation's shapes: those
    come from ``jax.eval_shape`` of the reset, the render and the policy's init, which
    compiles none of them (compiling them cost about 30 s on a CPU)."""
    if not isinstance(policy, policies.LearnedPolicy):
        return None
    scenes, env_keys, names, _ = make_trials(env, "basic", 1)
    tokens = jnp.asarray(tokenizer([objects.instruction(names[0])]))

    def start(params, env_keys, scenes, tokens):
        st = jax.vmap(env.reset)(env_keys, scenes)
        return (policies.observe_batch(env, st),
                policy.init(params, jax.random.PRNGKey(0), st, tokens)["grasp"])

    shapes = jax.eval_shape(start, params, _take(env_keys, np.arange(1)),
                            _take(scenes, np.arange(1)), tokens)
    obs, grasp = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
    fn = nn_jit(lambda p, o, t, r, g: policy.chunk(p, o, t, r, grasp=g)[0])
    jax.block_until_ready(fn(params, obs, tokens, jax.random.PRNGKey(0), grasp))
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(params, obs, tokens, jax.random.PRNGKey(i), grasp))
        times.append(1e3 * (time.perf_counter() - t0))
    return float(np.median(times))


# recording a batch's frames on the way costs T x B x cameras x H x W x 3 bytes on the device
INLINE_FRAMES_BYTES = 1 << 30


def _frames_fit(env: GraspEnv, evaluator: Evaluator, trials: int) -> bool:
    """Whether a rollout batch's frames (its two cameras at every step) fit
    ``INLINE_FRAMES_BYTES``; without ``max_batch`` the batch is bounded by every object's
    ``trials``."""
    size = int(env.cfg.image_size)
    batch = evaluator.max_batch or trials * len(objects.NAMES)
    return evaluator.num_steps * batch * 2 * size * size * 3 <= INLINE_FRAMES_BYTES


_EVALUATORS: dict = {}   # (sim config, max_batch) -> (env, Evaluator): its compiled rollouts
_KEEP_EVALUATORS = 4


def evaluator_for(sim, max_batch: int) -> tuple[GraspEnv, Evaluator]:
    """The env and ``Evaluator`` of a world (``config.sim``) and batch, kept for the process:
    the next ``evaluate`` call in it (seeds and variants of one table) reuses the rollouts it
    compiled (a rollout's key holds the policy's architecture, prefix, replanning and dataset
    statistics: ``loading.Loaded``). The last ``_KEEP_EVALUATORS`` worlds are kept."""
    key = (sim.to_json(), int(max_batch))
    if key not in _EVALUATORS:
        while len(_EVALUATORS) >= _KEEP_EVALUATORS:
            _EVALUATORS.pop(next(iter(_EVALUATORS)))
        env = GraspEnv(sim)
        _EVALUATORS[key] = (env, Evaluator(env, int(sim.episode_length), int(max_batch)))
    return _EVALUATORS[key]


def evaluate(config, checkpoints: list[str], conditions: list[str], trials: int,
             output: str, videos: int = 0) -> dict:
    from posa_jax import viz
    ev = config.eval
    env, evaluator = evaluator_for(config.sim, int(ev.max_batch))
    prefix = prefix_of(config)
    resolved = [resolve_policy(c, env, int(ev.replan_every), prefix)  # no compile
                for c in checkpoints]
    if ev.get("blank_images", False):  # the diagnostic: a policy must fail without its cameras
        for r in resolved:
            if isinstance(r.policy, policies.LearnedPolicy):
                r.policy.blank_images = True
                r.label += "_blank"
            r.arch_key += "blank"
    os.makedirs(output, exist_ok=True)
    results = dict(meta=dict(conditions=conditions, trials_per_object=trials,
                             replan_every=int(ev.replan_every),
                             prefix_steps=prefix[0], prefix_schedule=prefix[1],
                             episode_length=int(config.sim.episode_length),
                             **provenance(),
                             seeds=f"EVAL_SEEDS block per condition from "
                                   f"{scene_lib.EVAL_SEEDS[0]}"),
                   policies={})
    for r in resolved:
        label, pol, params, tok, arch = r.label, r.policy, r.params, r.tokenizer, r.arch_key
        cells = {}
        ms = inference_ms(pol, params, env, tok)
        filmed = videos and isinstance(pol, policies.LearnedPolicy)
        inline = filmed and _frames_fit(env, evaluator, trials)
        for i, cond in enumerate(conditions):
            # the video's episodes are recorded in the first condition's own rollout when
            # their frames fit (one compiled rollout less), else by a rollout of their own below
            keep = [k * trials for k in range(videos)] if inline and i == 0 else ()
            m, secs = evaluator.run(pol, arch, params, tok, cond, trials,
                                    targets=tuple(ev.objects) or None, keep_frames=keep)
            if "frames" in m:
                kept = [k for k in keep if k < len(m["objects"])]
                viz.write_videos(m.pop("frames"), os.path.join(output, "videos"), label,
                                 list(m["objects"]), np.asarray(kept))
            cells[cond] = summarize(m, ms, secs)
            cells[cond]["inference_ms_per_call"] = ms
            if ms is not None:
                cells[cond]["inference_ms_per_action"] = ms / int(ev.replan_every)
            print(f"[eval] {label:>12s} {cond:>18s}: {100 * cells[cond]['success_rate']:5.1f}% "
                  f"of {cells[cond]['trials']} ({secs:.1f} s; " + ", ".join(
                      f"{o} {v['successes']}/{v['trials']}"
                      for o, v in cells[cond]["per_object"].items()) + ")", flush=True)
        results["policies"][label] = cells
        if filmed and not inline:
            rec = evaluator.rollout_for(arch, pol, record_obs=True)
            scenes, env_keys, names, idx = video_trials(env, conditions[0], ev.objects, videos)
            tokens = jnp.asarray(tok([objects.instruction(names[i]) for i in idx]))
            traj = jax.device_get(rec(params, _take(env_keys, idx), _take(scenes, idx), tokens,
                                      jax.random.PRNGKey(7)))
            viz.write_videos(traj, os.path.join(output, "videos"), label, names, idx)
    with open(os.path.join(output, "results.json"), "w") as f:
        json.dump(results, f, indent=1)
    with open(os.path.join(output, "results.md"), "w") as f:
        f.write(viz.results_table(results))
    viz.distance_curves(results, os.path.join(output, "distance_curves.png"))
    return results


def main(argv=None):
    from absl import app, flags
    from ml_collections import config_flags

    config_flags.DEFINE_config_file("config", None, "config file with sim and eval sections")
    flags.DEFINE_multi_string("checkpoint", None, "workdir/export dir, or expert / random")
    flags.DEFINE_string("conditions", None, "comma-separated; default config.eval.conditions")
    flags.DEFINE_integer("trials", None, "episodes per object per condition")
    flags.DEFINE_string("output", None, "output dir (default <first checkpoint>/eval)")
    flags.DEFINE_string("tasks", None, "comma-separated long-horizon / spatial tasks "
                        "(posa_jax.sim.tasks): a stage table instead of the grasp conditions")
    flags.DEFINE_string("combos", "eval", "tasks only: instruction combos, eval (held out) / all")
    flags.mark_flags_as_required(["config", "checkpoint"])

    def _main(rest):
        from posa_jax.cli import refuse_positional
        refuse_positional(rest, "several checkpoints: --checkpoint A --checkpoint B")
        from absl import logging
        logging.set_verbosity(logging.WARNING)  # orbax logs every save at INFO
        compile_cache.enable()
        f = flags.FLAGS
        cfg = f.config
        trials = f.trials or int(cfg.eval.trials)
        out = f.output or cfg.eval.output or os.path.join(
            f.checkpoint[0] if os.path.isdir(f.checkpoint[0]) else "runs", "eval")
        if f.tasks:
            from posa_jax import task_eval
            names = [t.strip() for t in f.tasks.split(",") if t.strip()]
            task_eval.evaluate_tasks(cfg, f.checkpoint, names, trials, out, f.combos)
        else:
            conds = parse_conditions(f.conditions or cfg.eval.conditions)
            evaluate(cfg, f.checkpoint, conds, trials, out, int(cfg.eval.videos))
        print(open(os.path.join(out, "results.md")).read())
        print(f"[eval] results in {os.path.abspath(out)}")

    app.run(_main, argv=argv)


if __name__ == "__main__":
    main()
