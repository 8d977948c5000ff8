"""How long two evaluation rollouts over one world take to trace and lower (CPU or GPU).

    python -m experiments.bench_rollout_trace [--out experiments/results/rollout_trace.json]

The evaluator's world at 32 px with one object slot, 4 basic trials per training object, the
expert's rollout and then the random policy's, both recording frames, each traced and lowered
in this one process. The first trace runs MJX's Python; the second can reuse its jaxprs
(``posa_jax.sim.env``). Neither is compiled.
"""

from __future__ import annotations

import argparse
import json
import os
import time


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="experiments/results/rollout_trace.json")
    args = ap.parse_args()
    import jax
    import jax.numpy as jnp

    from posa_jax import evaluate as E, loading
    from posa_jax.provenance import provenance
    from posa_jax.sim import objects
    from posa_jax.sim.defaults import sim_config
    from posa_jax.sim.env import GraspEnv

    cfg = sim_config()
    cfg.image_size, cfg.num_slots = 32, 1
    env = GraspEnv(cfg)
    evaluator = E.Evaluator(env, int(cfg.episode_length), max_batch=0)
    scenes, env_keys, names, _ = E.make_trials(env, "basic", 4)
    result = dict(world="sim_config() at 32 px, 1 slot", episodes=len(names),
                  steps=int(cfg.episode_length), provenance=provenance(), rollouts={})
    for spec in ("expert", "random"):
        r = loading.resolve_policy(spec, env, 10)
        tokens = jnp.asarray(r.tokenizer([objects.instruction(n) for n in names]))
        fn = evaluator.rollout_for(r.arch_key, r.policy, record_obs=True)
        t0 = time.perf_counter()
        traced = fn.trace(r.params, env_keys, scenes, tokens, jax.random.PRNGKey(0))
        t1 = time.perf_counter()
        traced.lower()
        t2 = time.perf_counter()
        result["rollouts"][spec] = dict(trace_s=round(t1 - t0, 2), lower_s=round(t2 - t1, 2))
        print(f"[bench_rollout_trace] {spec}: trace {t1 - t0:.1f} s, lower {t2 - t1:.1f} s",
              flush=True)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=2)
    print(f"[bench_rollout_trace] wrote {args.out}")


if __name__ == "__main__":
    main()
