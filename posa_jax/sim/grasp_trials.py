"""The held-out episodes of the grasp conditions: their seeds (a block of 10^5 per condition in
``scene.EVAL_SEEDS``, never used by demo generation), their scenes and env keys
(``make_trials``), and which of them a video records (``video_trials``). The grasp counterpart
of ``posa_jax.sim.task_trials``; used by the evaluation, the diagnostics and the figures.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from posa_jax.sim import objects, scene as scene_lib
from posa_jax.sim.env import GraspEnv


def eval_seeds(condition: str, n: int) -> np.ndarray:
    """Held-out seeds, a separate block of 10^5 per condition."""
    lo = scene_lib.EVAL_SEEDS[0] + scene_lib.CONDITIONS.index(condition) * 100_000
    return scene_lib.check_seeds(lo + np.arange(n), "eval")


def make_trials(env: GraspEnv, condition: str, trials: int, targets=None):
    """Scenes for ``trials`` episodes per target object of ``condition`` (held-out seeds).
    ``targets``: object names (default: the condition's; ignored for unseen_objects, whose
    targets are the held-out set)."""
    if condition == "unseen_objects" or not targets:
        targets = None
    prior = scene_lib.make_prior(condition, num_slots=int(env.cfg.num_slots),
                                 disk_radius=float(env.cfg.disk_radius), targets=targets)
    ids = np.repeat(np.asarray(prior.targets, np.int32), trials)
    seeds = eval_seeds(condition, ids.size)
    keys = jax.vmap(scene_lib.seed_key)(jnp.asarray(seeds))
    scenes = _sampler(prior)(keys, ids)
    env_keys = jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys)
    names = [objects.NAMES[i] for i in ids]
    return scenes, env_keys, names, seeds


@functools.lru_cache(maxsize=None)
def _sampler(prior: scene_lib.ScenePrior):
    return jax.jit(jax.vmap(lambda k, t: scene_lib.sample(k, prior, t)))


def video_trials(env: GraspEnv, condition: str, targets, n: int):
    """(scenes, env keys, object names, indices [n]) of the recorded episodes: one held-out
    scene per evaluated object (``targets``, as the cells are judged), the first ``n``."""
    scenes, env_keys, names, _ = make_trials(env, condition, 1, tuple(targets) or None)
    return scenes, env_keys, names, np.arange(min(n, len(names)))
