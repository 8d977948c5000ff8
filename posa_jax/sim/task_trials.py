"""The episodes of a long-horizon or spatial task (``posa_jax.sim.tasks``): its seeds, scenes and
goals (``make_trials``), and the scripted plan expert rolled out on them (``expert_rollout``).

Shared by the demo generation (``posa_jax.data.generate_tasks``) and the stage-wise evaluation
(``posa_jax.task_eval``), both a layer above the sim.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from posa_jax.sim import expert_multi, scene as scene_lib, tasks
from posa_jax.sim.task_env import TaskEnv


@dataclasses.dataclass
class Trials:
    scenes: object
    goals: tasks.Goal
    env_keys: jax.Array
    expert_keys: jax.Array
    combos: list
    instructions: list
    seeds: np.ndarray

    @property
    def args(self):
        return self.env_keys, self.expert_keys, self.scenes, self.goals


def task_seeds(task: str, n: int, split: str = "eval", first: int = 0) -> np.ndarray:
    """Seeds of a task: a block of 10^5 per task inside the split's range (eval: after the
    grasp conditions' blocks; train: from 500,000, above the grasp protocol's seeds)."""
    k = list(tasks.TASKS).index(tasks.get_task(task).name)
    if split == "eval":
        lo = scene_lib.EVAL_SEEDS[0] + (len(scene_lib.CONDITIONS) + k) * 100_000 + first
    else:
        lo = 500_000 + k * 100_000 + first
    return scene_lib.check_seeds(lo + np.arange(n), split)


def make_trials(env: TaskEnv, n: int, split: str = "all", seed_split: str = "eval",
                first: int = 0) -> Trials:
    """n episodes cycling over the combos of ``split`` ('all', 'train', 'eval')."""
    prior = tasks.make_prior(env.spec.name, split=split, num_slots=int(env.cfg.num_slots))
    seeds = task_seeds(env.spec.name, n, seed_split, first)
    keys = jax.vmap(scene_lib.seed_key)(jnp.asarray(seeds))
    combo = jnp.arange(n, dtype=jnp.int32) % len(prior.combos)
    scenes, goals = jax.jit(jax.vmap(lambda k, c: tasks.sample(k, prior, c)))(keys, combo)
    ek = jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys)
    xk = jax.vmap(lambda k: jax.random.fold_in(k, 2))(keys)
    scenes, goals, ek, xk = jax.device_put((scenes, goals, ek, xk))  # committed: no recompile
    chosen = [prior.combos[int(c)] for c in np.asarray(combo)]
    return Trials(scenes, goals, ek, xk, chosen,
                  [tasks.instruction(env.spec, c) for c in chosen], seeds)


def expert_rollout(env: TaskEnv, num_steps: int, with_obs: bool = False):
    """fn(env_keys, expert_keys, scenes, goals) -> traj (see expert_multi.make_rollout)."""
    ro = expert_multi.make_rollout(env, expert_multi.PlanExpert(env), num_steps, with_obs)
    return lambda *a: ro(*a)[1]
