"""Stage-wise evaluation of the long-horizon and spatial tasks (paper Table 2 style).

    env = TaskEnv(sim_config(), "box_long")
    trials = make_trials(env, 100, split="all")          # sim.task_trials: held-out eval seeds
    traj = jax.jit(expert_rollout(env, env.cfg.episode_length))(*trials.args)
    m = stage_metrics(jax.device_get(traj))
    cell = summarize(env.spec, m)                         # per-stage + overall rates, 95% CIs
    print(stage_table({"expert": {"box_long": cell}}))

A trajectory here is the grasp evaluation's ([T, B, ...] success / done / failed) plus ``stage``
[T, B, NS] (latched stage flags) and ``seg`` where an expert records it. A stage's rate counts
episodes that reached it (stages are ordered: reaching stage s implies all before it); overall
is the last stage, as in the paper ("counted only when all stages are successfully completed").
``policy_rollout`` runs a ``posa_jax.policies`` policy on a task env (same contract as
``posa_jax.evaluate.make_rollout``); the grasp evaluation path is not touched.
"""

from __future__ import annotations

import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from posa_jax.loading import prefix_of, resolve_policy
from posa_jax.provenance import provenance
from posa_jax.sim import rollout as rollout_lib, tasks
from posa_jax.sim.task_env import TaskEnv
from posa_jax.sim.task_trials import expert_rollout, make_trials
from posa_jax.stats import wilson

STAGE_LABELS = {"open_put_down": "Open&Put down", "pick_up": "Pick up", "put_in": "Put in",
                "at_side": "At side", "pick_end": "Pick (named end)",
                "place_side": "Place at side"}


def policy_rollout(env: TaskEnv, policy, num_steps: int):
    """fn(params, env_keys, scenes, goals, tokens [B, L], rng) -> traj [T, B, ...] with ee,
    success, done, failed, stage. ``policy``: the posa_jax.policies contract."""
    def record(st, act, nst, info, t):
        ee = jax.vmap(lambda s: env.proprio(s.data)[1])(nst)
        return dict(ee=ee, success=nst.success, done=nst.done, failed=nst.failed,
                    stage=nst.stage)

    def rollout(params, env_keys, scenes, goals, tokens, rng):
        st = jax.vmap(env.reset)(env_keys, scenes, goals)
        return rollout_lib.run_policy(env, policy, params, st, tokens, rng, num_steps,
                                      rollout_lib.record_with(record))[3]
    return rollout


def stage_metrics(traj: dict) -> dict[str, np.ndarray]:
    """Per-episode: stage [B, NS] reached, success [B], steps_to_success [B] (NaN if none),
    stage_step [B, NS] first step each stage was reached (NaN if never), failed [B]."""
    stage = np.asarray(traj["stage"], bool)                  # [T, B, NS]
    succ = np.asarray(traj["success"], bool)
    reached = stage.any(0)
    first = np.where(reached, stage.argmax(0) + 1, np.nan)
    return dict(stage=reached, success=succ[-1], stage_step=first,
                steps_to_success=np.where(succ[-1], succ.argmax(0) + 1, np.nan),
                failed=np.asarray(traj["failed"], bool)[-1])


def summarize(spec: tasks.TaskSpec, m: dict, combos=None) -> dict:
    """{trials, stages: {name: {rate, ci95, successes}}, overall: {...}, per_combo (if given)}."""
    n = int(m["success"].size)

    def cell(x):
        k = int(np.sum(x))
        return dict(successes=k, rate=k / max(n, 1), ci95=list(wilson(k, n)))

    out = dict(trials=n, stages={s: cell(m["stage"][:, i]) for i, s in enumerate(spec.stages)},
               overall=cell(m["success"]), diverged=int(np.sum(m["failed"])))
    steps = m["steps_to_success"]
    out["steps_to_success"] = float(np.nanmean(steps)) if np.isfinite(steps).any() else None
    if combos is not None:
        per = {}
        for c in sorted(set(map(tuple, combos))):
            idx = np.asarray([tuple(x) == c for x in combos])
            per[tasks.instruction(spec, c)] = dict(trials=int(idx.sum()),
                                                   successes=int(m["success"][idx].sum()))
        out["per_combo"] = per
    return out


def stage_table(results: dict) -> str:
    """Markdown: one table per task, rows = policies, columns = its stages + Overall (%).
    ``results``: {policy: {task: summarize(...)}}."""
    by_task: dict = {}
    for pol, cells in results.items():
        for task, cell in cells.items():
            by_task.setdefault(task, []).append((pol, cell))
    lines = []
    for task, rows in by_task.items():
        stages = tasks.get_task(task).stages
        head = [STAGE_LABELS.get(s, s) for s in stages] + ["Overall", "n"]
        lines += [f"### {task}: \"{tasks.get_task(task).template}\"", "",
                  "| Method | " + " | ".join(head) + " |",
                  "|---" * (len(head) + 1) + "|"]
        for pol, cell in rows:
            vals = [f"{100 * cell['stages'][s]['rate']:.1f}" for s in stages]
            vals += [f"{100 * cell['overall']['rate']:.1f}", str(cell["trials"])]
            lines.append(f"| {pol} | " + " | ".join(vals) + " |")
        lines.append("")
    return "\n".join(lines)


def evaluate_tasks(config, checkpoints: list[str], task_names: list[str], trials: int,
                   output: str, split: str = "eval") -> dict:
    """Stage-wise evaluation of policies on tasks; writes results.json and results.md.

    ``checkpoints``: workdirs / export folders, or ``expert`` (the task's plan expert) or
    ``random``. ``split``: which instruction combos ('eval' = the held-out ones, 'all').
    Seeds come from the task's evaluation block (``sim.task_trials.task_seeds``), never from generation.
    """
    for name in task_names:
        tasks.get_task(name)  # unknown names fail before any compile
    replan = int(config.eval.replan_every)
    results: dict = {}
    for name in task_names:
        env = TaskEnv(config.sim, name)
        steps = int(env.cfg.episode_length)
        tr = make_trials(env, trials, split=split)
        for spec in checkpoints:
            t0 = time.time()
            if spec == "expert":
                label = "expert"
                traj = jax.jit(expert_rollout(env, steps))(*tr.args)
            else:
                r = resolve_policy(spec, env, replan, prefix_of(config))
                label, pol, params, tok = r.label, r.policy, r.params, r.tokenizer
                tokens = jnp.asarray(tok(tr.instructions))
                fn = jax.jit(policy_rollout(env, pol, steps))
                traj = fn(params, tr.env_keys, tr.scenes, tr.goals, tokens,
                          jax.random.PRNGKey(0))
            m = stage_metrics(jax.device_get(traj))
            cell = summarize(env.spec, m, tr.combos)
            cell["seconds"] = time.time() - t0
            results.setdefault(label, {})[name] = cell
            print(f"[eval] {label:>12s} {name:>14s}: overall "
                  f"{100 * cell['overall']['rate']:5.1f}% of {cell['trials']} "
                  f"({cell['seconds']:.1f} s)", flush=True)
    table = stage_table(results)
    os.makedirs(output, exist_ok=True)
    out = dict(meta=dict(tasks=task_names, trials=trials, combos=split, replan_every=replan,
                         prefix=list(prefix_of(config)),
                         **provenance()),
               results=results, table_markdown=table)
    with open(os.path.join(output, "results.json"), "w") as f:
        json.dump(out, f, indent=1)
    with open(os.path.join(output, "results.md"), "w") as f:
        f.write(table)
    return out
