"""Where a training step's time goes, for one config: device step vs host data vs the real loop.

    python -m experiments.bench_train --config configs/sim_grasp.py \
        [--config.data.decode_threads=4 ...] [--out experiments/results/bench_train.json] [--quick]

Writes a synthetic RLDS dataset of the config's shapes (``tests/synthetic.make_episodes``:
episodes of the generator's format, drawn rather than simulated, so no MJX time is spent)
through the real writer, opens it with the real loader, and measures, in this order:
(a) compile time of the jitted train step and of the validation loss;
(b) the train step alone on one batch already on the device (steps/s);
(c) the loader alone: batches/s out of ``WindowLoader`` (its prefetch thread as configured),
    and with the host->device copy;
(d) the training loop as ``posa_jax.train`` runs it (next batch, copy, step, read the previous
    step's loss), steps/s, and the share of the loop spent waiting for data; then, to place
    its shortfall against (b), the same loop without the loss reads, and on one batch with
    them;
(e) the same loop on the split resident on the device (``posa_jax.data.resident``,
    ``config.data.loader="device"``): its set-up, the gather alone, the loop, and both loops
    as a share of (b);
(f) ``--dispatch`` steps per dispatch (``config.train.steps_per_dispatch``, one ``lax.scan``):
    its compile, the scan alone on one stacked batch (the device's rate without the host's
    per-step dispatches), and the loop over ``ResidentLoader.take``.
The slowest of (b) and (c) bounds (d); the JSON says which. ``--quick`` shrinks the run for a CPU.
``--config.<key>=<value>`` overrides the config as in ``posa_jax.train`` (the JSON records them).
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time


import jax  # noqa: E402
import numpy as np  # noqa: E402
from absl import app, flags  # noqa: E402
from ml_collections import config_flags  # noqa: E402
from jax.sharding import NamedSharding, PartitionSpec  # noqa: E402

import posa_jax  # noqa: E402,F401
from posa_jax import compile_cache  # noqa: E402
from posa_jax.config import validate_config  # noqa: E402
from posa_jax.jit import nn_jit  # noqa: E402
from posa_jax.provenance import provenance  # noqa: E402
from posa_jax.tokenizer import make_tokenizer  # noqa: E402
from posa_jax.train import (build_model_and_params, data_mesh, initial_state,  # noqa: E402
                             make_val_loss, open_data, random_params, resident_loader,
                             shard_batch, unread_rows)
from posa_jax.training import make_multi_step, make_optimizer, make_train_step  # noqa: E402
from posa_jax.data.synthetic import write_dataset  # noqa: E402


def rate(fn, seconds: float, min_calls: int = 3) -> tuple[float, int]:
    """Calls fn() for about ``seconds`` (at least ``min_calls`` times); returns (calls/s, n)."""
    n, t0 = 0, time.perf_counter()
    while n < min_calls or time.perf_counter() - t0 < seconds:
        fn()
        n += 1
    return n / (time.perf_counter() - t0), n


def main(argv=None):
    argv = list(argv or sys.argv)
    config_flags.DEFINE_config_file("config", "configs/sim_grasp.py", "config file",
                                    lock_config=True)
    flags.DEFINE_string("out", "experiments/results/bench_train.json", "JSON result")
    flags.DEFINE_integer("episodes", 64, "synthetic episodes")
    flags.DEFINE_integer("length", 100, "steps per synthetic episode")
    flags.DEFINE_float("seconds", 10.0, "time per measurement")
    flags.DEFINE_bool("quick", False, "a small CPU run")
    flags.DEFINE_integer("dispatch", 8, "steps per dispatch of stage (f); 0 skips it")
    overrides = [a for a in argv[1:] if a.startswith("--config.")]
    app.run(lambda _: bench(flags.FLAGS, overrides), argv=argv)


def bench(args, overrides: list[str]):
    # compiles here then also serve a training run that follows on the same machine
    cache = compile_cache.enable()
    cfg = args.config
    episodes, length, seconds = args.episodes, args.length, args.seconds
    if args.quick:
        episodes, length, seconds = 8, 40, 2.0
        cfg.train.batch_size = 8
    validate_config(cfg)
    result = dict(config=config_flags.get_config_filename(args["config"]),
                  overrides=overrides, batch_size=cfg.train.batch_size,
                  image_size=cfg.model.image_size,
                  decode_threads=cfg.data.decode_threads,
                  vit_attention=[cfg.model[k].attention_impl for k in ("clip_vision", "dino")],
                  provenance=provenance(), compile_cache=cache is not None,
                  synthetic=dict(episodes=episodes, length=length))

    def save():
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)

    start = time.perf_counter()

    def log(msg):
        print(f"[bench_train +{time.perf_counter() - start:.0f} s] {msg}")

    tmp = tempfile.mkdtemp(prefix="bench_train_")
    result["dataset_seconds"] = write_dataset(tmp, cfg.data.name, episodes, length,
                                              cfg.model.image_size)
    save()
    log(f"synthetic dataset written ({result['dataset_seconds']:.1f} s)")
    cfg.data.dir = tmp
    tokenizer = make_tokenizer(cfg)
    _, loader = open_data(cfg, tokenizer, "train", True, cfg.train.batch_size)
    mesh = data_mesh()
    repl = NamedSharding(mesh, PartitionSpec())
    data_sh = NamedSharding(mesh, PartitionSpec("data"))
    t0 = time.perf_counter()
    model, params = build_model_and_params(cfg, tokenizer)
    result["init_params_s"] = time.perf_counter() - t0
    log(f"params initialised ({result['init_params_s']:.1f} s, compile included)")
    if jax.default_backend() != "cpu":  # the same init compiled for the host's CPU backend
        t0 = time.perf_counter()
        jax.block_until_ready(random_params(model, cfg.seed, on_host=True))
        result["init_params_on_host_s"] = time.perf_counter() - t0
        log(f"params initialised on the host ({result['init_params_on_host_s']:.1f} s, "
            "compile and the copy to the device included)")
    t0 = time.perf_counter()
    tx = make_optimizer(cfg.optim, params)
    state = jax.block_until_ready(initial_state(params, tx, cfg.seed, repl,
                                                ema=float(cfg.train.ema_decay) > 0))
    result["init_train_state_s"] = time.perf_counter() - t0
    step_fn = nn_jit(make_train_step(model, cfg, tx), in_shardings=(repl, data_sh),
                     out_shardings=(repl, repl), donate_argnums=0)
    it = iter(loader)
    batch = shard_batch(next(it), data_sh)
    log(f"train state built ({result['init_train_state_s']:.1f} s), first batch on the device")

    # (a) compiles
    t0 = time.perf_counter()
    state, metrics = step_fn(state, batch)
    jax.block_until_ready(metrics)
    result["compile_train_step_s"] = time.perf_counter() - t0
    save()
    log(f"train step compiled ({result['compile_train_step_s']:.1f} s)")
    val = make_val_loss(model)
    t0 = time.perf_counter()
    jax.block_until_ready(val(state.params, batch, 0))
    result["compile_val_loss_s"] = time.perf_counter() - t0
    save()
    log(f"val loss compiled ({result['compile_val_loss_s']:.1f} s)")

    # (b) device step alone
    box = {"state": state}

    def device_step():
        box["state"], m = step_fn(box["state"], batch)
        return m

    jax.block_until_ready(device_step())
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        m = device_step()
        n += 1
    jax.block_until_ready(m)
    result["device_step_per_s"] = n / (time.perf_counter() - t0)
    save()
    log(f"device step alone: {result['device_step_per_s']:.1f} steps/s")

    # (c) loader alone, then with the copy to the device
    result["loader_batches_per_s"], _ = rate(lambda: next(it), seconds)
    result["loader_copy_batches_per_s"], _ = rate(
        lambda: jax.block_until_ready(shard_batch(next(it), data_sh)), seconds)
    save()
    log(f"loader: {result['loader_batches_per_s']:.1f} batches/s, with copy "
          f"{result['loader_copy_batches_per_s']:.1f}")

    # (d) the training loop
    lag = max(1, int(cfg.train.metrics_lag))

    def loop(next_batch, fn=None, steps=1, read=True):
        """(steps/s, data-wait share) of posa_jax.train's loop over ``next_batch``: each
        dispatch's loss read ``metrics_lag`` steps late and never while it is the last one
        queued (``unread_rows``; ``read``; else only at the end);
        ``fn`` takes ``steps`` per call."""
        fn = fn or step_fn
        waited, pending, n, t0 = 0.0, [], 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            w = time.perf_counter()
            b = next_batch()
            waited += time.perf_counter() - w
            box["state"], m = fn(box["state"], b)
            pending.append(m)
            n += steps
            while read and len(pending) * steps > unread_rows(lag, steps):
                np.asarray(pending.pop(0)["loss"])  # a copy to the host, no device op
        jax.block_until_ready(pending)
        for m in pending:
            np.asarray(m["loss"])
        elapsed = time.perf_counter() - t0
        return n / elapsed, waited / elapsed

    bs = cfg.train.batch_size
    result["loop_steps_per_s"], result["loop_data_wait_fraction"] = loop(
        lambda: shard_batch(next(it), data_sh))
    result["loop_samples_per_s"] = result["loop_steps_per_s"] * bs
    bound = min(result["device_step_per_s"], result["loader_copy_batches_per_s"])
    result["bound_by"] = ("device" if bound == result["device_step_per_s"] else "host data")
    save()
    log(f"loop: {result['loop_steps_per_s']:.1f} steps/s "
          f"({result['loop_samples_per_s']:.0f} samples/s), data wait "
          f"{100 * result['loop_data_wait_fraction']:.0f}%; bound by {result['bound_by']}")
    # where the loop's shortfall against (b) goes: the same loop without the late loss reads,
    # and on (b)'s one batch with them
    result["loop_no_reads_steps_per_s"], _ = loop(lambda: shard_batch(next(it), data_sh),
                                                  read=False)
    result["loop_one_batch_steps_per_s"], _ = loop(lambda: batch)
    save()
    log(f"the loop without its loss reads: {result['loop_no_reads_steps_per_s']:.1f} steps/s; "
        f"on one batch with them: {result['loop_one_batch_steps_per_s']:.1f} "
        f"(the device step alone: {result['device_step_per_s']:.1f})")

    # (e) the same loop on the split resident on the device (config.data.loader="device")
    t0 = time.perf_counter()
    dev, result["resident_bytes"] = resident_loader(cfg, loader, tokenizer, bs, data_sh, repl)
    dit = iter(dev)
    jax.block_until_ready(next(dit))
    result["resident_setup_s"] = time.perf_counter() - t0
    result["resident_batches_per_s"], _ = rate(lambda: jax.block_until_ready(next(dit)),
                                               seconds)
    result["resident_loop_steps_per_s"], result["resident_loop_data_wait_fraction"] = loop(
        lambda: next(dit))
    result["resident_loop_samples_per_s"] = result["resident_loop_steps_per_s"] * bs
    result["resident_loop_vs_device_step"] = (result["resident_loop_steps_per_s"]
                                              / result["device_step_per_s"])
    result["host_loop_vs_device_step"] = (result["loop_steps_per_s"]
                                          / result["device_step_per_s"])
    save()
    log(f"resident split ({result['resident_bytes'] / 1e9:.2f} GB, set up in "
        f"{result['resident_setup_s']:.1f} s): gather {result['resident_batches_per_s']:.0f} "
        f"batches/s; loop {result['resident_loop_steps_per_s']:.1f} steps/s "
        f"({result['resident_loop_samples_per_s']:.0f} samples/s), "
        f"{100 * result['resident_loop_vs_device_step']:.0f}% of the device step alone "
        f"(host loader: {100 * result['host_loop_vs_device_step']:.0f}%)")

    # (f) several steps per dispatch (config.train.steps_per_dispatch): one lax.scan over a
    # stacked batch gathered in one call; alone on one stacked batch, then in the loop
    k = int(args.dispatch)
    if k > 1:
        multi = nn_jit(make_multi_step(make_train_step(model, cfg, tx)), donate_argnums=0,
                       in_shardings=(repl, NamedSharding(mesh, PartitionSpec(None, "data"))),
                       out_shardings=(repl, repl))
        stacked = dev.take(k)
        t0 = time.perf_counter()
        box["state"], m = multi(box["state"], stacked)
        jax.block_until_ready(m)
        result["dispatch_steps"] = k
        result["compile_multi_step_s"] = time.perf_counter() - t0
        calls, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            box["state"], m = multi(box["state"], stacked)
            calls += 1
        jax.block_until_ready(m)
        result["device_multi_step_per_s"] = calls * k / (time.perf_counter() - t0)
        result["multi_loop_steps_per_s"], result["multi_loop_data_wait_fraction"] = loop(
            lambda: dev.take(k), multi, k)
        result["multi_loop_samples_per_s"] = result["multi_loop_steps_per_s"] * bs
        result["multi_loop_vs_device_step"] = (result["multi_loop_steps_per_s"]
                                               / result["device_step_per_s"])
        result["multi_loop_vs_multi_step"] = (result["multi_loop_steps_per_s"]
                                              / result["device_multi_step_per_s"])
        save()
        log(f"{k} steps per dispatch (compiled in {result['compile_multi_step_s']:.1f} s): "
            f"alone {result['device_multi_step_per_s']:.1f} steps/s, loop "
            f"{result['multi_loop_steps_per_s']:.1f} steps/s "
            f"({result['multi_loop_samples_per_s']:.0f} samples/s), "
            f"{100 * result['multi_loop_vs_device_step']:.0f}% of the one-step device rate, "
            f"{100 * result['multi_loop_vs_multi_step']:.0f}% of the scan alone")
    loader.close()
    log(f"wrote {args.out}")


if __name__ == "__main__":
    main()
