"""Scripted-expert success on the long-horizon and spatial tasks, stage-wise (Table 2 style).

    python -m experiments.expert_tasks            # 100 scenes per task (GPU)
    python -m experiments.expert_tasks --quick    # CPU: a few scenes per task
    python -m experiments.expert_tasks --scenes 24 --tasks place_side,carrot_plate

Scenes cycle over every instruction combination of a task (held-out ones included), with the
tasks' evaluation seeds (``posa_jax.sim.task_trials.task_seeds``). Targets (the issue's): overall
expert success >= 85% on box_long and >= 90% on each spatial task. Writes
experiments/results/expert_tasks.json (numbers, the stage table, device, versions, seconds).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import posa_jax  # noqa: E402,F401  (XLA CPU flag before jax)

import jax  # noqa: E402
import numpy as np  # noqa: E402

from posa_jax import task_eval  # noqa: E402
from posa_jax.provenance import provenance  # noqa: E402
from posa_jax.sim import defaults, task_trials, tasks  # noqa: E402
from posa_jax.sim.task_env import TaskEnv  # noqa: E402

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "expert_tasks.json")
TARGETS = {"box_long": 0.85, "place_side": 0.90, "carrot_plate": 0.90}


def run_task(task: str, scenes: int, batch: int) -> dict:
    cfg = defaults.sim_config()
    cfg.render = False  # the expert reads state, not images
    env = TaskEnv(cfg, task)
    steps = int(env.cfg.episode_length)
    trials = task_trials.make_trials(env, scenes, split="all")
    fn = jax.jit(task_trials.expert_rollout(env, steps))
    parts, t0, first = [], time.time(), None
    for start in range(0, scenes, batch):
        idx = np.arange(start, start + batch) % scenes  # fixed batch: one compile
        sub = jax.tree.map(lambda x: x[idx], trials.args)
        traj = jax.device_get(fn(*sub))
        keep = min(batch, scenes - start)
        parts.append(jax.tree.map(lambda x: x[:, :keep], traj))
        first = first or time.time() - t0
        print(f"[{task}] {start + keep}/{scenes} scenes, {time.time() - t0:.0f} s", flush=True)
    traj = jax.tree.map(lambda *xs: np.concatenate(xs, axis=1), *parts)
    m = task_eval.stage_metrics(traj)
    cell = task_eval.summarize(env.spec, m, trials.combos)
    cell.update(seconds=time.time() - t0, first_batch_seconds=first, episode_length=steps,
                target_overall=TARGETS[task],
                meets_target=bool(cell["overall"]["rate"] >= TARGETS[task]),
                failed_instructions=[trials.instructions[b] + f" (seed {trials.seeds[b]})"
                                     for b in np.nonzero(~m["success"])[0]])
    return cell


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="CPU: 4 scenes per task")
    ap.add_argument("--scenes", type=int, default=None, help="scenes per task (default 100)")
    ap.add_argument("--batch", type=int, default=None)
    ap.add_argument("--tasks", default=",".join(tasks.TASKS))
    ap.add_argument("--output", default=OUT)
    a = ap.parse_args()
    scenes = a.scenes or (4 if a.quick else 100)
    batch = a.batch or (min(scenes, 4) if a.quick else min(scenes, 100))
    names = [t.strip() for t in a.tasks.split(",") if t.strip()]
    for t in names:
        tasks.get_task(t)
    cells = {t: run_task(t, scenes, batch) for t in names}
    table = task_eval.stage_table({"expert": cells})
    print(table)
    out = dict(mode="quick" if a.quick else "full", scenes_per_task=scenes, batch=batch,
               **provenance(),
               results={"expert": cells}, table_markdown=table)
    os.makedirs(os.path.dirname(os.path.abspath(a.output)), exist_ok=True)
    with open(a.output, "w") as f:
        json.dump(out, f, indent=1)
    print(f"wrote {a.output}")


if __name__ == "__main__":
    main()
