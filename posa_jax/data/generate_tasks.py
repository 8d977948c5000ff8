"""Demo generation for the long-horizon and spatial tasks (``posa_jax.sim.tasks``), by name.

    python -m posa_jax.data.generate --config configs/sim_grasp_world.py \\
        --config.generate.task=box_long --config.generate.num_episodes=16

``posa_jax.data.generate`` dispatches here when ``config.generate.task`` names a task. Episodes
cycle over the task's training combinations (held-out instructions never appear), with the
task's training seeds (``posa_jax.sim.task_trials.task_seeds``); the scripted plan expert runs in
batches of ``batch_size``; failed demos are dropped; kept ones are cut at success and have
the grasp demos' keys (``data.rollout_episodes``; ``episode_metadata`` {object,
condition = the task's name, seed, grid_cell = -1}: the RLDS schema's keys, side and end are in
the instruction) plus per-step ``stage`` [T, NS] (in memory; the RLDS writer keeps its schema).
Their gripper signal has one close/open pair per plan segment, so the anchor targets switch
from event to event (``posa_jax.anchors.next_event_points``).
"""

from __future__ import annotations

import time

import jax
import numpy as np

from posa_jax.data.rollout_episodes import episode_from_rollout
from posa_jax.sim import task_trials
from posa_jax.sim.task_env import TaskEnv


def generate_task(config, task: str, progress: bool = True) -> tuple[list[dict], dict]:
    """(kept episodes, summary) of ``config.generate.num_episodes`` demos of ``task``."""
    from tqdm import tqdm
    sc, gc = config.sim, config.generate
    env = TaskEnv(sc, task)
    n = int(gc.num_episodes) if int(gc.num_episodes) > 0 else 200
    trials = task_trials.make_trials(env, n, split="train", seed_split="train",
                                   first=int(gc.first_seed))
    B = int(gc.batch_size)
    fn = jax.jit(task_trials.expert_rollout(env, int(env.cfg.episode_length), with_obs=True))
    episodes, steps, t0 = [], 0, time.time()
    bar = tqdm(total=n, desc=f"{task} demos", disable=not progress)
    for start in range(0, n, B):
        idx = np.arange(start, start + B) % n
        traj = jax.device_get(fn(*jax.tree.map(lambda x: x[idx], trials.args)))
        for b in range(min(B, n - start)):
            k = start + b
            obj = trials.combos[k][0]
            ep = episode_from_rollout(traj, b, obj, task, int(trials.seeds[k]), -1)
            if ep is None:
                continue
            ep["stage"] = np.asarray(traj["stage"][: len(ep["action"]), b])
            ep["language_instruction"] = trials.instructions[k]
            episodes.append(ep)
            steps += len(ep["action"])
        bar.update(min(B, n - start))
    bar.close()
    wall = time.time() - t0
    return episodes, dict(task=task, attempted=n, successes=len(episodes),
                          success_rate=len(episodes) / max(n, 1), steps=steps, seconds=wall)
