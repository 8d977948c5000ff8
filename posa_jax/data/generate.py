"""Batched demo generation: the scripted expert on the paper's protocol, in MJX.

    python -m posa_jax.data.generate --config configs/sim_grasp_world.py \\
        --config.generate.data_dir=/tmp/posa_data --config.generate.num_episodes=16

The config needs a ``sim`` section (``posa_jax.sim.defaults.sim_config()``) and a ``generate``
section (see ``configs/sim_grasp_world.py``). Tasks follow the protocol (``scene.protocol``):
for each object, 25 grid cells x ``demos_per_cell`` demos, seeds consecutive from
``first_seed`` inside the training seed range. Batches of ``batch_size`` envs run through one
compiled rollout (lax.scan over steps, vmap over envs); failed demos are dropped. Each kept
episode is cut at the step its success is reached and returned as a dict of numpy arrays
(keys in ``data.rollout_episodes``); ``save_episodes`` hands them to
``posa_jax.data.rlds.write_episodes`` (or writes one .npz per episode if that is missing).
"""

from __future__ import annotations

import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from posa_jax.data.rollout_episodes import episode_from_rollout
from posa_jax.sim import expert as expert_lib, objects, scene as scene_lib
from posa_jax.sim.env import GraspEnv


def tasks_from_config(gc, objects_list) -> list[tuple[str, int, int]]:
    """[(object, cell, seed)] of the protocol, truncated to gc.num_episodes if > 0."""
    tasks = scene_lib.protocol(objects_list, int(gc.demos_per_cell), int(gc.first_seed))
    if int(gc.num_episodes) > 0:
        tasks = tasks[: int(gc.num_episodes)]
    scene_lib.check_seeds([t[2] for t in tasks], "train")
    return tasks


def demo_scenes(prior: scene_lib.ScenePrior, seeds, targets, cells, new_distractors=None):
    """The scenes [B] of demos (seeds, target catalog ids, grid cells: [B] int), with the env
    keys [B] that reset them and the expert's keys [B]. Also how a demo's scene is rebuilt from
    its metadata (posa_jax/diagnose.py --demo-scenes).

    new_distractors: an int k >= 1 redraws each scene's distractors from the seed's key folded
    with 3 and k (``scene.sample``'s distractor_rng): the target's pose, the appearance and the
    env key stay the demo's. None: the demo's own distractors."""
    keys = jax.vmap(scene_lib.seed_key)(seeds)
    def one(k, t, c):
        k_d = (None if new_distractors is None
               else jax.random.fold_in(jax.random.fold_in(k, 3), new_distractors))
        return scene_lib.sample(k, prior, t, c, distractor_rng=k_d)

    scenes = jax.vmap(one)(keys, targets, cells)
    k_env = jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys)
    k_exp = jax.vmap(lambda k: jax.random.fold_in(k, 2))(keys)
    return scenes, k_env, k_exp


def make_batch_fn(env: GraspEnv, prior: scene_lib.ScenePrior, num_steps: int,
                  yaw_noise: float = 0.0):
    """jit fn(seeds [B] int, targets [B] int, cells [B] int) -> (final EnvState, traj);
    ``yaw_noise``: the expert's executed-yaw perturbations (``sim.expert.Expert``)."""
    rollout = expert_lib.make_rollout(env, expert_lib.Expert(env, yaw_noise=yaw_noise),
                                      num_steps, with_obs=True)

    def run(seeds, targets, cells):
        scenes, k_env, k_exp = demo_scenes(prior, seeds, targets, cells)
        return rollout(k_env, k_exp, scenes)

    return jax.jit(run)


def generate(config, progress: bool = True) -> tuple[list[dict], dict]:
    """Runs the protocol; returns (kept episodes, summary dict). ``config.generate.task``
    naming a task of ``posa_jax.sim.tasks`` generates that task's demos instead."""
    from tqdm import tqdm
    sc, gc = config.sim, config.generate
    if gc.task:
        from posa_jax.data import generate_tasks
        return generate_tasks.generate_task(config, str(gc.task), progress)
    env = GraspEnv(sc)
    prior = scene_lib.make_prior(str(sc.condition), num_slots=int(sc.num_slots),
                                 disk_radius=float(sc.disk_radius))
    names = list(gc.objects or sc.objects or ())
    names = names or [objects.NAMES[i] for i in prior.targets]
    tasks = tasks_from_config(gc, names)
    B = int(gc.batch_size)
    run = make_batch_fn(env, prior, int(sc.episode_length),
                        float(gc.yaw_noise))
    episodes, steps, t0, t_compile = [], 0, time.time(), None
    bar = tqdm(total=len(tasks), desc="demos", disable=not progress)
    for start in range(0, len(tasks), B):
        chunk = tasks[start:start + B]
        pad = chunk + [chunk[-1]] * (B - len(chunk))  # fixed batch: one compile
        seeds = jnp.asarray([t[2] for t in pad], jnp.int32)
        targets = jnp.asarray([objects.index_of(t[0]) for t in pad], jnp.int32)
        cells = jnp.asarray([t[1] for t in pad], jnp.int32)
        _, traj = run(seeds, targets, cells)
        traj = jax.tree_util.tree_map(np.asarray, traj)
        if t_compile is None:
            t_compile = time.time() - t0
        for b, (name, cell, seed) in enumerate(chunk):
            ep = episode_from_rollout(traj, b, name, str(sc.condition), seed, cell)
            if ep is not None:
                episodes.append(ep)
                steps += len(ep["action"])
        bar.update(len(chunk))
        bar.set_postfix(kept=len(episodes))
    bar.close()
    wall = time.time() - t0
    summary = dict(attempted=len(tasks), successes=len(episodes),
                   success_rate=len(episodes) / max(len(tasks), 1), steps=steps,
                   mean_steps=steps / max(len(episodes), 1), seconds=wall,
                   first_batch_seconds=t_compile,
                   demos_per_minute=60.0 * len(episodes) / max(wall, 1e-9))
    return episodes, summary


def save_episodes(episodes: list[dict], data_dir: str, name: str, overwrite: bool = False) -> str:
    """Hands episodes to the RLDS writer; falls back to one .npz per episode."""
    try:
        from posa_jax.data import rlds
    except ImportError:
        rlds = None
    if rlds is not None and hasattr(rlds, "write_episodes"):
        return rlds.write_episodes(episodes, data_dir, name=name, overwrite=overwrite)
    out = os.path.join(data_dir, name)
    os.makedirs(out, exist_ok=True)
    for i, ep in enumerate(episodes):
        meta = ep["episode_metadata"]
        arrays = {k: v for k, v in ep.items() if k not in ("episode_metadata",)}
        np.savez_compressed(os.path.join(out, f"episode_{i:06d}.npz"), **arrays,
                            **{f"meta_{k}": v for k, v in meta.items()})
    return out


def main(argv):
    from posa_jax.cli import refuse_positional
    refuse_positional(argv)
    del argv
    from absl import flags
    from posa_jax import compile_cache
    compile_cache.enable()
    config = flags.FLAGS.config
    gc = config.generate
    if gc.data_dir:  # fail before minutes of generation, not after
        from posa_jax.data import rlds
        try:
            rlds.check_writable(str(gc.data_dir), str(gc.name),
                                overwrite=bool(gc.overwrite))
        except FileExistsError as err:
            raise SystemExit(f"{err} (--config.generate.name / .overwrite=True)") from None
    episodes, summary = generate(config)
    print("summary: " + ", ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}"
                                 for k, v in summary.items()))
    if gc.data_dir and episodes:
        path = save_episodes(episodes, str(gc.data_dir), str(gc.name),
                             bool(gc.overwrite))
        print(f"wrote {len(episodes)} episodes to {path}")


if __name__ == "__main__":
    import posa_jax  # noqa: F401  (XLA CPU flag before the backend starts)
    from absl import app
    from ml_collections import config_flags
    config_flags.DEFINE_config_file("config", None, "config file with sim and generate sections")
    app.run(main)
