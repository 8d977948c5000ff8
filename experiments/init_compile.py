"""What the parameter init's program costs to compile, and what it is made of.

    python -m experiments.init_compile --configs tiny,sim_grasp [--prng rbg] [--eager] \
        [--out experiments/results/init_compile_cpu.json]

For each config (a file under ``configs/``): the init program that ``posa_jax.train`` runs
(``train.params_init``, on the default backend, with ``nn_compiler_options``) traced, lowered
and compiled with each phase timed, then ``jax.eval_shape`` of the same function (the
shapes alone). It counts the lowered program's threefry calls (``_threefry_fold_in``,
``_threefry_split``, ``threefry2x32``: one per parameter and more, XLA inlines each one),
the optimised program's instructions, and its most frequent opcodes. ``--prng``: JAX's
default PRNG implementation for the run (e.g. ``rbg``, XLA's RngBitGenerator). With
``--eager`` the same init also runs op by op (no jit), twice: the first run's time is its
per-op compiles.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import re
import time

import jax

import posa_jax  # noqa: F401  (sets the CPU flag before the backend starts)
from posa_jax.config import load_config_file
from posa_jax.provenance import provenance

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
THREEFRY = re.compile(r"call @(_threefry_fold_in|_threefry_split|threefry2x32)\w*")
OPCODE = re.compile(r"= \S+ ([a-z][\w-]*)\(")


def measure(name: str, eager: bool = False) -> dict:
    from posa_jax import train as train_lib
    from posa_jax.models import policy as policy_lib
    from posa_jax.tokenizer import make_tokenizer
    config = load_config_file(os.path.join(ROOT, "configs", f"{name}.py"))
    model = train_lib.build_model(config, make_tokenizer(config))
    program, key = train_lib.params_init(model, config.seed)
    t0 = time.perf_counter()
    traced = program.trace(key)
    t1 = time.perf_counter()
    lowered = traced.lower()
    t2 = time.perf_counter()
    compiled = lowered.compile()
    t3 = time.perf_counter()
    params = jax.block_until_ready(compiled(key))
    t4 = time.perf_counter()
    jax.eval_shape(program, key)
    t5 = time.perf_counter()
    runs = {}
    if eager:  # the init op by op: every primitive compiles on its own, once per shape
        for run in ("eager_first_s", "eager_second_s"):
            t = time.perf_counter()
            jax.block_until_ready(policy_lib.init_params(model, jax.random.wrap_key_data(key)))
            runs[run] = time.perf_counter() - t
    optimised = compiled.as_text()
    calls = collections.Counter(m.group(1) for m in THREEFRY.finditer(lowered.as_text()))
    ops = collections.Counter(OPCODE.findall(optimised))
    return dict(parameters=int(sum(x.size for x in jax.tree.leaves(params))),
                leaves=len(jax.tree.leaves(params)), trace_s=t1 - t0, lower_s=t2 - t1,
                compile_s=t3 - t2, run_s=t4 - t3, eval_shape_s=t5 - t4, **runs,
                threefry_calls=dict(calls), optimised_instructions=sum(ops.values()),
                top_opcodes=dict(ops.most_common(12)))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--configs", default="tiny,sim_grasp")
    ap.add_argument("--prng", default="", help="jax_default_prng_impl for the run")
    ap.add_argument("--eager", action="store_true", help="also run the init op by op")
    ap.add_argument("--out", default="experiments/results/init_compile_cpu.json")
    args = ap.parse_args()
    if args.prng:
        jax.config.update("jax_default_prng_impl", args.prng)
    res = dict(provenance(), prng=jax.config.jax_default_prng_impl, configs={})
    for name in [c for c in args.configs.split(",") if c]:
        res["configs"][name] = r = measure(name, args.eager)
        print(f"[init_compile] {name}: {r['parameters']:,} parameters in {r['leaves']} leaves; "
              f"trace {r['trace_s']:.1f} s, lower {r['lower_s']:.1f} s, compile "
              f"{r['compile_s']:.1f} s; {r['optimised_instructions']:,} instructions; "
              f"threefry calls {r['threefry_calls']}"
              + (f"; eager {r['eager_first_s']:.1f} s, again {r['eager_second_s']:.1f} s"
                 if args.eager else ""), flush=True)
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
