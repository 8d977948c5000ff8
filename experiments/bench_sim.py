"""Benchmark of the MJX grasp world: physics steps/s and expert demo generation demos/minute.

    python -m experiments.bench_sim            # GPU: 1024 and 4096 envs, demo batch 256
    python -m experiments.bench_sim --quick    # CPU smoke run with tiny sizes

Physics: a jitted lax.scan of ``env.step`` (vmapped over envs, 10 physics substeps per control
step, per-env object shapes) under a moving joint command; steps/s counts physics substeps
times envs (target docs/design.md sec 6: >= 250k at 4096 envs on an H100). A bare ``mjx.step`` scan
on the same model (no env wrapper) is measured beside it. Demos: the full generation rollout
(expert + physics + two 96 px camera renders per step), successful demos per minute.
Writes experiments/results/bench_sim.json (device, versions, git commit, numbers).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import posa_jax  # noqa: E402,F401  (XLA CPU flag before jax)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import mjx  # noqa: E402

from posa_jax.sim import assets, defaults, scene as scene_lib  # noqa: E402
from posa_jax.sim.env import GraspEnv  # noqa: E402
from posa_jax.data import generate as gen  # noqa: E402
from posa_jax.provenance import provenance  # noqa: E402

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "bench_sim.json")


def _timed(fn, *args, repeats: int):
    t0 = time.time()
    out = jax.block_until_ready(fn(*args))
    first = time.time() - t0
    best = float("inf")
    for _ in range(repeats):
        t0 = time.time()
        out = jax.block_until_ready(fn(*args))
        best = min(best, time.time() - t0)
    return first, best, out


def bench_physics(env: GraspEnv, num_envs: int, control_steps: int, repeats: int) -> dict:
    prior = scene_lib.make_prior("basic", num_slots=int(env.cfg.num_slots))
    keys = jax.vmap(scene_lib.seed_key)(jnp.arange(num_envs))
    scenes = jax.jit(jax.vmap(lambda k: scene_lib.sample(k, prior)))(keys)
    st = jax.device_put(jax.jit(jax.vmap(env.reset))(keys, scenes))
    home = jnp.asarray(assets.HOME_QPOS, jnp.float32)

    def command(t):
        q = home + 0.3 * jnp.sin(0.2 * t + jnp.arange(7, dtype=jnp.float32))
        return jnp.zeros((num_envs, 17), jnp.float32).at[:, 9:16].set(q).at[:, 16].set(
            (t // 20) % 2)

    @jax.jit
    def run(st):
        def body(st, t):
            return jax.vmap(env.step)(st, command(t)), None
        return jax.lax.scan(body, st, jnp.arange(control_steps, dtype=jnp.float32))[0]

    first, best, out = _timed(run, st, repeats=repeats)
    n = num_envs * control_steps * env.substeps
    res = dict(num_envs=num_envs, control_steps=control_steps, substeps=env.substeps,
               compile_and_first_s=first, best_s=best, physics_steps_per_s=n / best,
               failed=int(np.asarray(out.failed).sum()))
    # bare mjx.step on the base model under the same commands: no per-env shapes, no
    # kinematics refresh, no success bookkeeping (the env wrapper's overhead is the gap)
    m = env.mjx_model

    @jax.jit
    def bare(d):
        def ctl(d, t):
            a = command(t)
            fing = assets.FINGER_MAX * (1.0 - a[:, 16:17])
            d = d.replace(ctrl=jnp.concatenate([a[:, 9:16], fing, fing], -1))
            d = jax.lax.scan(lambda d, _: (jax.vmap(lambda x: mjx.step(m, x))(d), None), d,
                             None, length=env.substeps)[0]
            return d, None
        return jax.lax.scan(ctl, d, jnp.arange(control_steps, dtype=jnp.float32))[0]

    first_b, best_b, _ = _timed(bare, st.data, repeats=repeats)
    res.update(bare_mjx_compile_and_first_s=first_b, bare_mjx_steps_per_s=n / best_b)
    return res


def bench_demos(cfg, batch: int, repeats: int) -> dict:
    env = GraspEnv(cfg)
    prior = scene_lib.make_prior("basic", num_slots=int(cfg.num_slots))
    run = gen.make_batch_fn(env, prior, int(cfg.episode_length))
    tasks = scene_lib.protocol(["bread", "carrot", "box", "water_bottle"], 8)[:batch]
    tasks += [tasks[-1]] * (batch - len(tasks))
    seeds = jnp.asarray([t[2] for t in tasks], jnp.int32)
    targets = jnp.asarray([scene_lib.objects.index_of(t[0]) for t in tasks], jnp.int32)
    cells = jnp.asarray([t[1] for t in tasks], jnp.int32)
    first, best, (st, _) = _timed(run, seeds, targets, cells, repeats=repeats)
    ok = int(np.asarray(st.success).sum())
    return dict(batch=batch, episode_length=int(cfg.episode_length),
                image_size=int(cfg.image_size), render=bool(env.use_render),
                compile_and_first_s=first, best_s=best, successes=ok,
                success_rate=ok / batch, demos_per_minute=60.0 * ok / best)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="tiny CPU sizes")
    ap.add_argument("--envs", default="1024,4096")
    ap.add_argument("--control-steps", type=int, default=20)
    ap.add_argument("--demo-batch", type=int, default=256, help="0: physics only")
    ap.add_argument("--out", default=OUT)
    args = ap.parse_args()
    envs = [4] if args.quick else [int(x) for x in args.envs.split(",")]
    control_steps = 3 if args.quick else args.control_steps
    repeats = 1 if args.quick else 3
    cfg = defaults.sim_config()
    cfg.render = False
    env = GraspEnv(cfg)
    result = dict(provenance(), quick=args.quick, physics=[], demos=None)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)

    def save():  # after every case: a run cut short keeps what it measured
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)

    for n in envs:
        r = bench_physics(env, n, control_steps, repeats)
        print(f"physics {n} envs: {r['physics_steps_per_s']:.0f} steps/s (bare mjx.step "
              f"{r['bare_mjx_steps_per_s']:.0f}), compile {r['compile_and_first_s']:.1f} s",
              flush=True)
        result["physics"].append(r)
        save()
    if not args.quick and args.demo_batch <= 0:
        print(f"wrote {args.out} (no demo benchmark: --demo-batch 0)")
        return
    dcfg = defaults.sim_config()
    if args.quick:
        dcfg.image_size, dcfg.episode_length = 32, 10
    r = bench_demos(dcfg, 2 if args.quick else args.demo_batch, repeats=1)
    print(f"demos: {r['demos_per_minute']:.1f} demos/min at batch {r['batch']} "
          f"({r['successes']}/{r['batch']} succeeded)", flush=True)
    result["demos"] = r
    save()
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
