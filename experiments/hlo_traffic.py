"""Where the train step's memory traffic comes from, read off its optimised HLO: the bytes each
top-level instruction writes, summed by the Flax scope of its ``op_name``
(``posa_jax.profiling.scope``). No accelerator needed; the fusions are those of the backend it
compiles for, so on a CPU this is an estimate of the GPU's traffic, not a measurement.

    python -m experiments.hlo_traffic --config configs/sim_grasp.py [--batch 8] \
        [--config.<key>=<value> ...] [--out experiments/results/hlo_traffic.json]

Counted: every instruction of the entry computation and of the loops' bodies (not the
instructions inside a fusion, whose results stay in registers), by the size of its result;
parameters, tuples, bitcasts and constants are left out. ``by_scope`` sums by top-level module
and direction (``fwd clip_vision``, ``bwd flow``; ``(top)`` is the optimizer and the loss
outside any module; the copies and casts XLA added count where their operand does, ``none``
what is left without an ``op_name``);
``top_scopes`` three modules deep with the op. The per-sample bytes of the batch-dependent
part is the total less the ``(top)`` share (the optimizer's, the same at any batch).
"""

from __future__ import annotations

import collections
import json
import os
import re
import sys
import tempfile
import time

import jax
from absl import app, flags
from jax.sharding import NamedSharding, PartitionSpec
from ml_collections import config_flags

from posa_jax.config import validate_config
from posa_jax.data.synthetic import write_dataset
from posa_jax.jit import nn_jit
from posa_jax.profiling import scope
from posa_jax.provenance import provenance
from posa_jax.tokenizer import make_tokenizer
from posa_jax.train import build_model_and_params, data_mesh, initial_state, open_data, \
    shard_batch
from posa_jax.training import make_optimizer, make_train_step

_BYTES = {"pred": 1, "s8": 1, "u8": 1, "s16": 2, "u16": 2, "f16": 2, "bf16": 2, "s32": 4,
          "u32": 4, "f32": 4, "s64": 8, "u64": 8, "f64": 8}
_SHAPE = re.compile(r"\b(" + "|".join(_BYTES) + r")\[([\d,]*)\]")
_SKIP = ("parameter", "get-tuple-element", "tuple", "bitcast", "constant")


def result_bytes(lhs_type: str) -> int:
    """Bytes of an instruction's result type text ('bf16[8,145,128]{2,1,0}', tuples too)."""
    total = 0
    for dtype, dims in _SHAPE.findall(lhs_type):
        n = 1
        for d in filter(None, dims.split(",")):
            n *= int(d)
        total += n * _BYTES[dtype]
    return total


def instructions(hlo_text: str):
    """(name, op, result bytes, op_name or None) of each instruction outside fused
    computations of an optimised HLO module's text. An instruction without an ``op_name`` (a
    layout copy or cast XLA added) takes its first operand's."""
    fused, known = False, {}
    for line in hlo_text.splitlines():
        if line and not line.startswith(" "):
            if "{" in line:  # a computation's header: skip fusions' bodies and scalar reducers
                name = line.split()[1 if line.startswith("ENTRY") else 0].lstrip("%")
                fused = name.startswith(("fused_", "wrapped_")) or bool(
                    re.search(r"->\s*\w+\[\]", line))
            continue
        if fused or " = " not in line:
            continue
        lhs, rhs = line.split(" = ", 1)
        head = rhs.split("(", 1)[0].split()
        op = head[-1] if head else "?"
        if op in _SKIP:
            continue
        m = re.search(r'op_name="([^"]*)"', line)
        name = re.sub(r"^(ROOT\s+)?%?", "", lhs.strip())
        op_name = m.group(1) if m else None
        if op_name is None:  # a copy or cast XLA added: its first operand's scope
            first = re.search(r"\(%([\w.\-]+)", rhs)
            op_name = known.get(first.group(1)) if first else None
        known[name] = op_name
        yield name, op, result_bytes(" ".join(head[:-1])), op_name


def traffic(hlo_text: str, top: int = 30) -> dict:
    """The bytes of ``instructions`` summed by scope (module docstring)."""
    by, count, leaf = collections.Counter(), collections.Counter(), collections.Counter()
    for _, _, nbytes, op_name in instructions(hlo_text):
        key = scope(op_name) if op_name else "none"
        by[key] += nbytes
        count[key] += 1
        leaf[scope(op_name, 3, True) if op_name else "none"] += nbytes
    total = sum(by.values()) or 1
    rows = lambda c, n: [dict(scope=k, gb=v / 1e9, share=v / total)  # noqa: E731
                         for k, v in c.most_common(n)]
    return dict(total_gb=total / 1e9, instructions=sum(count.values()),
                by_scope=[dict(r, instructions=count[r["scope"]]) for r in rows(by, 40)],
                top_scopes=rows(leaf, top))


def main(argv=None):
    argv = list(argv or sys.argv)
    config_flags.DEFINE_config_file("config", "configs/sim_grasp.py", "config file",
                                    lock_config=False)
    flags.DEFINE_integer("batch", 8, "batch size of the compiled step")
    flags.DEFINE_string("out", "experiments/results/hlo_traffic.json", "JSON result")
    overrides = [a for a in argv[1:] if a.startswith("--config.")]
    app.run(lambda _: run(flags.FLAGS, overrides), argv=argv)


def run(args, overrides):
    cfg = args.config
    cfg.train.batch_size = args.batch
    validate_config(cfg)
    tmp = tempfile.mkdtemp(prefix="hlo_traffic_")
    # 60-step episodes give about 52 windows each: enough of them for one batch
    write_dataset(tmp, cfg.data.name, max(8, args.batch // 40 + 2), 60, cfg.model.image_size)
    cfg.data.dir = tmp
    tokenizer = make_tokenizer(cfg)
    _, loader = open_data(cfg, tokenizer, "train", True, args.batch)
    mesh = data_mesh()
    repl, data_sh = NamedSharding(mesh, PartitionSpec()), NamedSharding(mesh,
                                                                       PartitionSpec("data"))
    model, params = build_model_and_params(cfg, tokenizer)
    tx = make_optimizer(cfg.optim, params)
    state = initial_state(params, tx, cfg.seed, repl, ema=float(cfg.train.ema_decay) > 0)
    batch = shard_batch(next(iter(loader)), data_sh)
    step = nn_jit(make_train_step(model, cfg, tx), in_shardings=(repl, data_sh),
                  out_shardings=(repl, repl))
    t0 = time.perf_counter()
    compiled = step.lower(state, batch).compile()
    print(f"[hlo_traffic] compiled at batch {args.batch} in {time.perf_counter() - t0:.1f} s",
          flush=True)
    cost = compiled.cost_analysis() or {}
    if isinstance(cost, list):  # older jax: one dict per program
        cost = cost[0] if cost else {}
    out = dict(provenance(), config=config_flags.get_config_filename(args["config"]),
               overrides=overrides, batch_size=args.batch, backend=jax.default_backend(),
               cost_analysis={k: cost[k] for k in ("flops", "bytes accessed") if k in cost},
               **traffic(compiled.as_text()))
    fixed = sum(r["gb"] for r in out["by_scope"] if r["scope"].endswith("(top)"))
    out["per_sample_mb"] = 1e3 * (out["total_gb"] - fixed) / args.batch
    for r in out["by_scope"][:12]:
        print(f"[hlo_traffic]   {r['gb']:8.3f} GB {100 * r['share']:5.1f}%  {r['scope']}")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(out, f, indent=2)
    print(f"[hlo_traffic] wrote {args.out}", flush=True)


if __name__ == "__main__":
    main()
