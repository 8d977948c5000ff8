"""Train a PosA policy on an RLDS dataset.

    python -m posa_jax.train --config configs/sim_grasp.py --workdir runs/grasp \
        [--config.train.batch_size=64 ...]

One jit-compiled train step, data-parallel over every local device (a ``Mesh`` with one
``data`` axis: batches are split across it, parameters replicated; the same code runs on 1 or N
devices, and on several hosts with ``--config.train.distributed=True``). A workdir that already
holds checkpoints is resumed from its newest complete one (state, rng and data position), so a
run killed at any moment and restarted with the same command ends bit-identical to an
uninterrupted one. Scalars go to TensorBoard event files in ``<workdir>/tb`` (and W&B when
``config.train.wandb``); a progress bar shows the step rate and ETA.
"""

from __future__ import annotations

import collections
import contextlib
import functools
import json
import math
import os
import sys
import threading
import time

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from posa_jax import checkpoint as ckpt_lib
from posa_jax import compile_cache, trace_cache
from posa_jax.config import validate_config
from posa_jax.data import rlds
from posa_jax.data.windows import WindowLoader
from posa_jax.jit import nn_jit
from posa_jax.models import policy as policy_lib
from posa_jax.tokenizer import make_tokenizer
from posa_jax.training import (init_train_state, make_multi_step, make_optimizer,
                               make_train_step)


class NonFiniteLoss(RuntimeError):
    pass


_IMPORTED = time.time()


def process_seconds() -> float:
    """Seconds since this process started (Linux's /proc; elsewhere since this module was
    imported)."""
    try:
        with open("/proc/self/stat") as f:
            start_ticks = float(f.read().rsplit(")", 1)[1].split()[19])
        with open("/proc/uptime") as f:
            uptime = float(f.read().split()[0])
        return uptime - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return time.time() - _IMPORTED


def data_mesh() -> Mesh:
    return Mesh(np.asarray(jax.devices()), ("data",))


def shard_batch(batch: dict, sharding: NamedSharding) -> dict:
    """Host-local numpy batch -> global jax arrays split over the ``data`` axis."""
    if jax.process_count() == 1:
        return jax.device_put(batch, sharding)
    return {k: jax.make_array_from_process_local_data(sharding, v) for k, v in batch.items()}


def initial_state(params, tx, seed: int, sharding: NamedSharding, ema: bool = False):
    """The step-0 TrainState, placed with ``sharding``. One compiled program: built eagerly,
    each of the optimizer state's hundreds of leaves costs a dispatch and, on a GPU, a small
    compile of its own. ``params`` may sit on one device (an init on the host, or a kept
    init program's output): they are placed with ``sharding`` first."""
    return nn_jit(lambda p: init_train_state(p, tx, jax.random.PRNGKey(seed), ema),
                  out_shardings=sharding)(jax.device_put(params, sharding))


def resolve_epochs(config, windows: int, batch_size: int) -> None:
    """``config.train.num_epochs`` > 0: sets ``train.num_steps`` and ``optim.total_steps`` to
    ceil(num_epochs * windows / batch_size) in place (the saved config holds the result)."""
    epochs = float(config.train.num_epochs)
    if epochs <= 0:
        return
    steps = int(math.ceil(epochs * windows / batch_size))
    config.train.num_steps = steps
    config.optim.total_steps = steps
    print(f"[train] {epochs:g} epochs of {windows} windows at batch {batch_size}: "
          f"{steps} steps", file=sys.stderr)


def scale_to_batch(config, batch_size: int) -> None:
    """``config.optim.reference_batch`` > 0 and ``batch_size`` (global) another batch: keeps the
    schedule in samples, in place. With r = batch_size / reference_batch: ``optim.lr`` times r
    (``optim.lr_scaling`` "linear") or sqrt(r) ("sqrt"), ``optim.warmup_steps`` and
    ``optim.anchor_warmup_steps`` divided by r (rounded, at least 1 where they were > 0), and
    ``train.ema_decay`` raised to the power r (the same averaging span in samples). Then
    ``reference_batch`` becomes ``batch_size``, so the saved config resolves to itself."""
    ref = int(config.optim.get("reference_batch", 0))
    if ref <= 0 or ref == batch_size:
        return
    r = batch_size / ref
    o, t = config.optim, config.train
    before = (o.lr, o.warmup_steps, o.anchor_warmup_steps, t.ema_decay)
    o.lr = float(o.lr) * (r if o.get("lr_scaling", "linear") == "linear" else math.sqrt(r))
    for key in ("warmup_steps", "anchor_warmup_steps"):
        if int(o[key]) > 0:
            o[key] = max(1, int(round(int(o[key]) / r)))
    if float(t.ema_decay) > 0:
        t.ema_decay = float(t.ema_decay) ** r
    o.reference_batch = batch_size
    print(f"[train] batch {batch_size} against the config's reference batch {ref} "
          f"({o.get('lr_scaling', 'linear')} lr): lr {before[0]:g} -> {o.lr:g}, warm-up "
          f"{before[1]} -> {o.warmup_steps} steps, anchor warm-up {before[2]} -> "
          f"{o.anchor_warmup_steps} steps, EMA decay {before[3]:g} -> {t.ema_decay:.6g}",
          file=sys.stderr)


def compile_summary(c: dict) -> str:
    """One line of ``CompileClock.read()``'s totals."""
    return (f"compiles: trace {c['trace_s']:.1f} s, lower {c['lower_s']:.1f} s, XLA "
            f"{c['backend_compile_s'] - c['cache_load_s']:.1f} s for "
            f"{c['backend_programs'] - c['cache_hits']} programs, {c['cache_hits']} loaded from "
            f"the cache in {c['cache_load_s']:.1f} s")


def startup_phases(startup: dict) -> dict:
    """``{phase: seconds since the previous phase}`` from ``train``'s ``startup_seconds``
    (``{phase: seconds since the process started}``, in order)."""
    out, last = {}, 0.0
    for key, v in startup.items():
        out[key], last = v - last, v
    return out


def random_params(model, seed: int, on_host: bool = False, config=None, init=None):
    """The policy's random params. ``on_host``: compiled for and run on the host's CPU backend,
    then put on the default device (where that is an accelerator, its compile of the init can
    take a minute: 55.6 s for configs/sim_grasp.py on an H100 host). ``config``: the init's
    trace is kept (``posa_jax.trace_cache``, program "init_params"), so a warm start does not
    trace the model's init. ``init``: ``params_init``'s pair, where the caller has it."""
    init, key = init or params_init(model, seed, on_host, config)
    if not host_init(on_host):
        return init(key)
    with jax.default_device(key.sharding.device_set.pop()):
        params = init(key)
    return jax.device_put(params, jax.devices()[0])


def host_init(on_host: bool) -> bool:
    """Whether the init runs on the host's CPU backend rather than the default device."""
    return bool(on_host) and jax.default_backend() != "cpu"


def params_init(model, seed: int, on_host: bool = False, config=None):
    """(the init program: key data uint32[2] -> params, the key data of
    ``jax.random.key(seed)`` on the device the init runs on). With ``config`` the program is
    a ``trace_cache.cached_jit``; its ``eval_shape(key)`` gives the params' shapes without a
    trace where the trace was kept."""
    def init(key_data):
        return policy_lib.init_params(model, jax.random.wrap_key_data(key_data))

    key = jax.random.key_data(jax.random.key(seed))
    if host_init(on_host):
        from posa_jax import nn_compiler_options
        jit, platforms = functools.partial(jax.jit, compiler_options=nn_compiler_options()), \
            ("cpu",)
        key = jax.device_put(key, jax.devices("cpu")[0])
    else:
        jit, platforms = nn_jit, None
    if config is None:
        return jit(init), key
    return trace_cache.cached_jit(init, "init_params", config, repr(model.end_query_tokens),
                                  jit=jit, platforms=platforms), key


def build_model(config, tokenizer):
    return policy_lib.build_policy(config, tokenizer(config.model.end_query)[0])


def make_params(model, config, init=None):
    """The policy's random (or pretrained, see ``posa_jax.weights``) params; ``init``:
    ``params_init``'s pair, where the caller has it."""
    params = random_params(model, config.seed, bool(config.train.init_on_host), config, init)
    if config.pretrained.clip or config.pretrained.dino:
        from posa_jax.pretrained import load_pretrained_into
        params = load_pretrained_into(params, config)
    return params


def build_model_and_params(config, tokenizer):
    """The policy and its params."""
    model = build_model(config, tokenizer)
    return model, make_params(model, config)


def abstract_state(model, config, sharding: NamedSharding, ema: bool, init):
    """(optimizer, the TrainState's shapes and dtypes placed with ``sharding``), without
    making any parameters: what a restore and the train step's compile need. The params'
    shapes come off ``init`` (``params_init``'s pair, with a config): no trace where the
    init's trace was kept."""
    program, key = init
    params = program.eval_shape(key)
    tx = make_optimizer(config.optim, params)
    shapes = jax.eval_shape(
        lambda p: init_train_state(p, tx, jax.random.PRNGKey(config.seed), ema), params)
    return tx, jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding,
                                       weak_type=x.weak_type), shapes)


class Precompile:
    """``fn.lower(*specs).compile()`` on a background thread. XLA compiles without holding
    the GIL, so the caller goes on meanwhile; jit's own caches then serve ``fn``'s first call
    with arguments of those shapes and shardings. ``times``: the process seconds at which the
    lowering and the compile ended (the lowering shares the GIL with the caller's Python).
    ``wait()`` joins and re-raises its error."""

    def __init__(self, fn, *specs):
        self.error = None
        self.times = {}

        def run():
            try:
                lowered = fn.lower(*specs)
                self.times["lowered"] = process_seconds()
                lowered.compile()
                self.times["compiled"] = process_seconds()
            except BaseException as err:  # noqa: BLE001 - handed to wait()
                self.error = err

        self.thread = threading.Thread(target=run, name="precompile", daemon=True)
        self.thread.start()

    def wait(self) -> None:
        self.thread.join()
        if self.error is not None:
            raise self.error


def open_data(config, tokenizer, split: str, shuffle: bool, per_host_batch: int):
    ds = rlds.load_dataset(config.data.dir, config.data.name, split)
    if config.data.skip_bad_episodes:
        from posa_jax.data.check import scan
        bad = scan(ds)
        for b in bad:
            print(f"[train] skipping {b['split']} episode {b['episode']} ({b['file']}): "
                  f"{b['error']}", file=sys.stderr)
        if bad:
            ds = ds.without(b["episode"] for b in bad)
    m = config.model
    rlds.check_compatible(ds, m.image_size, m.action_dim, m.num_cameras, m.state_dim)
    loader = WindowLoader(ds, tokenizer, ds.stats, per_host_batch, chunk=m.chunk,
                          seed=config.seed, shuffle=shuffle,
                          block_episodes=config.data.block_episodes or None,
                          prefetch=config.data.prefetch, num_shards=jax.process_count(),
                          decode_threads=int(config.data.decode_threads),
                          shard_index=jax.process_index(),
                          relative=bool(config.model.relative_actions),
                          chunk_steps=bool(config.model.chunk_step_stats),
                          action_mode=str(config.model.action_mode))
    return ds, loader


def open_train_data(config, tokenizer, per_host_batch: int, sharding, data_sharding):
    """The training split and its loader: ``open_data``'s host loader, or the split resident on
    the device (``posa_jax.data.resident``), as ``config.data.loader`` and the device budget
    choose; the choice and why are printed."""
    from posa_jax.data import resident

    ds, host = open_data(config, tokenizer, "train", True, per_host_batch)
    m = config.model
    need = resident.estimate_bytes(host.episode_lengths, int(m.image_size),
                                   int(m.num_cameras), int(m.state_dim), host.codec.width,
                                   int(m.chunk))
    kind, why = resident.choose_loader(
        str(config.data.loader), need,
        resident.device_budget(float(config.data.device_budget_gb)), jax.process_count())
    print(f"[train] data: the {kind} loader ({why})", file=sys.stderr)
    if kind == "host":
        return ds, host
    host.close()
    t0 = time.time()
    every = max(1, len(ds) // 10)

    def progress(i, n):
        if i % every == 0 or i == n:
            print(f"[train] data: {i}/{n} episodes packed", file=sys.stderr)

    loader, nbytes = resident_loader(config, host, tokenizer, per_host_batch, sharding,
                                     data_sharding, progress)
    print(f"[train] data: {loader.num_windows} windows of {len(ds)} episodes on the device "
          f"({nbytes / 1e9:.2f} GB) in {time.time() - t0:.1f} s", file=sys.stderr)
    return ds, loader


def resident_loader(config, host, tokenizer, per_host_batch: int, sharding, data_sharding,
                    progress=None):
    """(``data.resident.ResidentLoader``, its bytes) of the split behind the host loader
    ``host``: packed with the host loader's codec and statistics, shuffled as ``open_data``
    shuffles the training split."""
    from posa_jax.data import resident

    packed = resident.pack(host.dataset, tokenizer, host.stats, host.codec,
                           int(config.model.chunk), progress)
    loader = resident.ResidentLoader(packed, per_host_batch, seed=config.seed, shuffle=True,
                                     block_episodes=config.data.block_episodes or None,
                                     sharding=sharding, data_sharding=data_sharding)
    return loader, packed.nbytes


class Scalars:
    """TensorBoard (and optionally W&B) scalar logging from the main process."""

    def __init__(self, workdir: str, config):
        self.tb = self.wandb = None
        if jax.process_index() != 0:
            return
        from tensorboardX import SummaryWriter
        self.tb = SummaryWriter(os.path.join(workdir, "tb"))
        if config.train.wandb:
            import wandb
            self.wandb = wandb.init(project=config.train.wandb_project,
                                    config=ckpt_lib.config_to_dict(config), dir=workdir)

    def write(self, step: int, scalars: dict) -> None:
        if self.tb is None:
            return
        for k, v in scalars.items():
            self.tb.add_scalar(k, v, step)
        self.tb.flush()
        if self.wandb is not None:
            self.wandb.log(scalars, step=step)

    def close(self):
        if self.tb is not None:
            self.tb.close()
        if self.wandb is not None:
            self.wandb.finish()


# validation metrics kept beside the loss (when the model computes them)
VAL_METRICS = ("action", "keypoint", "grasp_point_cm", "grasp_yaw_deg")


def make_val_loss(model):
    """Jitted (params, batch, i) -> (the batch's loss, its ``VAL_METRICS``) with the fixed rng
    key ``PRNGKey(i)``. ``i`` is traced, so one program serves every validation batch (static,
    it compiled once per batch index: 16 compiles at the end of a run with val_batches=16)."""
    def _val(params, batch, i):
        loss, metrics = policy_lib.compute_loss(model, params, batch, jax.random.PRNGKey(i))
        return loss, {k: metrics[k] for k in VAL_METRICS if k in metrics}

    return nn_jit(_val)


def evaluate_loss(eval_fn, state, loader, sharding, num_batches: int) -> tuple[float, dict]:
    """Mean validation loss and metrics over the first ``num_batches`` batches (fixed order
    and rng)."""
    loader.load_state_dict({"epoch": 0, "index": 0})
    vals, mets = [], []
    for i, batch in zip(range(num_batches), iter(loader)):
        loss, m = eval_fn(state.eval_params, shard_batch(batch, sharding), i)
        vals.append(float(loss))
        mets.append({k: float(v) for k, v in m.items()})
    if not vals:
        return float("nan"), {}
    return float(np.mean(vals)), {k: float(np.mean([m[k] for m in mets])) for k in mets[0]}


def train(config, workdir: str, progress: bool = True) -> dict:
    """Runs (or resumes) training to ``config.train.num_steps``; returns a summary dict. The
    workdir's lock (``checkpoint.WorkdirLock``) is held throughout: a second training of the
    same workdir stops at once with ``checkpoint.WorkdirBusy`` naming the holder."""
    validate_config(config)
    if config.train.distributed:
        jax.distributed.initialize()
    with ckpt_lib.WorkdirLock(workdir) if jax.process_index() == 0 else \
            contextlib.nullcontext():
        return _train(config, workdir, progress)


def _train(config, workdir: str, progress: bool) -> dict:
    mesh = data_mesh()
    n_dev = mesh.devices.size
    gbs = config.train.batch_size
    if gbs % n_dev:
        raise ValueError(f"config.train.batch_size={gbs} is not divisible by the {n_dev} devices "
                         f"of the data mesh; use a multiple of {n_dev}")
    per_host = gbs // jax.process_count()
    startup = {"start": process_seconds()}  # phase -> seconds since the process started
    clock_at_start = compile_cache.CompileClock.start()  # where the start-up's compiles go
    compiles = None  # their totals at the first step
    tokenizer = make_tokenizer(config)
    repl = NamedSharding(mesh, PartitionSpec())
    data_sh = NamedSharding(mesh, PartitionSpec("data"))
    train_ds, loader = open_train_data(config, tokenizer, per_host, data_sh, repl)
    stats = train_ds.stats
    scale_to_batch(config, gbs)
    resolve_epochs(config, loader.num_windows, gbs)
    val_loader = None
    try:
        _, val_loader = open_data(config, tokenizer, "val", False, per_host)
    except ValueError as err:  # no val split, or too few windows for one batch
        print(f"[train] no validation: {err}", file=sys.stderr)
    changed = ckpt_lib.check_workdir(workdir, config, stats)  # writes nothing yet
    startup["data"] = process_seconds()

    # The train step compiles on a thread from the state's shapes while the parameters are
    # made (a resumed run makes none: its state comes from the checkpoint). On the 2-core CPU
    # the two share the cores and the overlap gains nothing (docs/timings.md); a GPU host's
    # spare cores are what it is for.
    model = build_model(config, tokenizer)
    ema = float(config.train.ema_decay) > 0
    init = params_init(model, config.seed, bool(config.train.init_on_host), config)
    tx, like_state = abstract_state(model, config, repl, ema, init)
    step_fn_raw = make_train_step(model, config, tx)
    # traced once per machine and code version (posa_jax.trace_cache): a warm start skips
    # the trace of the model and its lowering
    closes_over = repr(model.end_query_tokens)
    step_fn = trace_cache.cached_jit(step_fn_raw, "train_step", config, closes_over, jit=nn_jit,
                                     in_shardings=(repl, data_sh),
                                     out_shardings=(repl, repl), donate_argnums=0)
    # config.train.steps_per_dispatch > 1: that many steps in one compiled lax.scan over a
    # stacked batch [k, B, ...]
    stacked_sh = NamedSharding(mesh, PartitionSpec(None, "data"))
    multi_fn = trace_cache.cached_jit(make_multi_step(step_fn_raw), "multi_step", config,
                                      closes_over, jit=nn_jit, donate_argnums=0,
                                      in_shardings=(repl, stacked_sh),
                                      out_shardings=(repl, repl))
    eval_fn = make_val_loss(model)

    state_bytes = sum(math.prod(x.shape) * x.dtype.itemsize for x in jax.tree.leaves(like_state))
    ckpt_lib.check_writable(workdir, (config.train.keep_checkpoints + 2) * state_bytes)
    ckpts = ckpt_lib.RunCheckpoints(workdir, keep=config.train.keep_checkpoints)
    restored = ckpts.restore_latest(like_state, strict=bool(config.train.strict_resume),
                                    log=lambda msg: print(msg, file=sys.stderr))
    start = 0
    if restored is not None:
        start, state, data_pos, meta = restored
        loader.load_state_dict(data_pos)
        print(f"[train] resumed {workdir} at step {start}", file=sys.stderr)
        if changed:
            print("[train] settings changed since the last run of this workdir (training "
                  "goes on with the new ones):\n  " + "\n  ".join(changed), file=sys.stderr)
    ckpt_lib.write_run_files(workdir, config, stats)  # only once the restore has succeeded
    startup["restore"] = process_seconds()
    total = config.train.num_steps
    k = int(config.train.steps_per_dispatch)
    it = iter(loader)
    first = None  # the first dispatch's batch, read before the parameters are made
    if start < total:
        n = dispatch_length(start, total, k, int(config.train.checkpoint_every))
        batch = next(it) if n == 1 else next_batches(loader, it, n)
        first = (n, loader.state_dict(), shard_batch(batch, data_sh if n == 1 else stacked_sh))
        compiling = Precompile(step_fn if n == 1 else multi_fn, like_state, first[2])
    startup["first_batch"] = process_seconds()
    if restored is None:
        params = make_params(model, config, init)
        startup["params"] = process_seconds()
        state = initial_state(params, tx, config.seed, repl, ema=ema)
        startup["state"] = process_seconds()
    step_compile = None  # when the first dispatch's program was lowered and compiled
    if first is not None:
        compiling.wait()
        startup["compile"] = process_seconds()
        step_compile = compiling.times
    scalars = Scalars(workdir, config)
    bar = None
    if progress and jax.process_index() == 0:
        from tqdm import tqdm
        bar = tqdm(total=total, initial=start, desc="train", unit="step", dynamic_ncols=True)
    last_good = start if start else None
    t0, seen, stopped_at = time.time(), 0, None
    waits = {"data_s": 0.0, "since": t0, "seen": 0}  # the loop's wait for host batches
    history_path = os.path.join(workdir, "train_history.json")
    history = ckpt_lib.read_json(history_path) if start and os.path.exists(history_path) else []
    history = [h for h in history if h["step"] <= start]
    # metrics are read ``metrics_lag`` steps late, and never from the dispatch just queued
    # (``unread_rows``; a non-finite loss is caught then), so the host queues that many steps
    # ahead of the device
    lag = max(1, int(config.train.metrics_lag))
    pending: collections.deque = collections.deque()

    def log_pending(keep: int) -> None:
        while len(pending) > keep:
            _check_and_log(pending.popleft(), scalars, bar, history, config, t0, seen, gbs,
                           last_good, waits)

    first_step_s = None  # time to the first step, from the process's start
    step = start
    try:
        while step < total:
            n = dispatch_length(step, total, k, int(config.train.checkpoint_every))
            tw = time.time()
            try:
                if first is not None:  # read, placed and compiled for above
                    n, position, batch = first
                    first = None
                else:
                    batch = next(it) if n == 1 else next_batches(loader, it, n)
                    position = loader.state_dict()
            except rlds.DatasetReadError:
                if step > (last_good or 0) and step not in ckpts.unreadable_steps:
                    ckpts.save(step, state, position, {"step": step, "time": time.time()})
                    ckpts.wait()
                    print(f"[train] saved step {step}, the last sound state: a resume goes on "
                          "from there", file=sys.stderr)
                raise
            waits["data_s"] += time.time() - tw
            if n == 1:
                state, metrics = step_fn(state, shard_batch(batch, data_sh))
                pending.append((step, metrics))
            else:
                state, metrics = multi_fn(state, shard_batch(batch, stacked_sh))
                pending.extend(zip(range(step, step + n), metric_rows(metrics, n)))
            if first_step_s is None:
                jax.block_until_ready(metrics)
                first_step_s = startup["first_step"] = process_seconds()
                phases = ", ".join(f"{k} {v:.1f}" for k, v in startup_phases(startup).items())
                compiles = compile_cache.CompileClock.read(since=clock_at_start)
                traced = ", ".join(f"{k} {v}" for k, v in
                                   trace_cache.sources(init[0], step_fn, multi_fn).items())
                print(f"[train] first step done {first_step_s:.1f} s after the process "
                      f"started ({phases} s); {compile_summary(compiles)}; traces: {traced}",
                      file=sys.stderr)
            seen += n
            done = step = step + n
            log_pending(unread_rows(lag, n))
            out_of_time = 0 < config.train.max_seconds < time.time() - t0
            if done % config.train.checkpoint_every == 0 or done == total or out_of_time:
                log_pending(0)
                if done in ckpts.unreadable_steps:  # an unreadable step of an earlier run
                    print(f"[train] not saving step {done}: its unreadable checkpoint is still "
                          "in the way (see above)", file=sys.stderr)
                else:
                    ckpts.save(done, state, position, {"step": done, "time": time.time()})
                    last_good = done
                ckpt_lib.write_json(history_path, history)
                if val_loader is not None and (done % config.train.val_every == 0
                                               or done == total):
                    vl, vm = evaluate_loss(eval_fn, state, val_loader, data_sh,
                                           config.train.val_batches)
                    scalars.write(done, {"val/loss": vl, **{f"val/{key}": v
                                                             for key, v in vm.items()}})
                    history.append({"step": done, "val_loss": vl,
                                    **{f"val_{key}": v for key, v in vm.items()}})
                    if math.isfinite(vl):
                        ckpts.save_best(done, state.eval_params, vl)
                if out_of_time:
                    stopped_at = done
                    print(f"[train] time budget of {config.train.max_seconds} s used; stopped at "
                          f"step {done} (run the same command again to continue)",
                          file=sys.stderr)
                    break
        log_pending(0)
    finally:
        ckpts.wait()
        ckpts.close()
        scalars.close()
        if bar is not None:
            bar.close()
    export = ckpt_lib.export_params(workdir, jax.device_get(state.eval_params)) \
        if jax.process_index() == 0 else None
    summary = dict(workdir=os.path.abspath(workdir), steps=stopped_at or total,
                   finished=stopped_at is None, resumed_from=start,
                   export=export, devices=n_dev, seconds=time.time() - t0,
                   first_step_seconds=first_step_s, startup_seconds=startup,
                   startup_compiles=compiles, step_compile_seconds=step_compile,
                   traces=trace_cache.sources(init[0], step_fn, multi_fn),
                   loader=type(loader).__name__,
                   last=history[-1] if history else None)
    ckpt_lib.write_json(history_path, history)
    return summary


def dispatch_length(step: int, total: int, k: int, checkpoint_every: int) -> int:
    """Steps the next dispatch takes from ``step``: ``k`` when the k-aligned block of k steps
    that starts there ends before the next checkpoint and ``total``, else 1. A function of the
    step alone, so a resumed run dispatches exactly as an uninterrupted one."""
    if k <= 1 or step % k:
        return 1
    return k if step + k <= total and (step % checkpoint_every) + k <= checkpoint_every else 1


def unread_rows(lag: int, n: int) -> int:
    """Metric rows left unread after a dispatch of ``n`` steps: ``lag``, and never fewer than
    the dispatch itself, so the host blocks on a dispatch's metrics only once the next one is
    queued behind it. (At 8 steps per dispatch and a lag of 4, reading the dispatch just
    queued made the host wait for it before it gathered and queued the next, so the device
    idled in between; that loop ran at 90% of the scan alone on an H200,
    results/gpu/call_h200_889d97c.)"""
    return max(int(lag), int(n))


def next_batches(loader, it, n: int) -> dict:
    """The loader's next ``n`` batches stacked [n, B, ...]: one gather on the device for the
    resident loader (``take``), else ``n`` host batches stacked."""
    if hasattr(loader, "take"):
        return loader.take(n)
    batches = [next(it) for _ in range(n)]
    return {key: np.stack([b[key] for b in batches]) for key in batches[0]}


def metric_rows(metrics: dict, n: int) -> list:
    """The metrics [n] of a multi-step dispatch as n calls, call i giving step i's dict of
    numpy scalars; the first call fetches all n to the host, the others reuse them."""
    fetch = functools.cache(lambda: jax.device_get(metrics))
    return [functools.partial(lambda i: {k: v[i] for k, v in fetch().items()}, i)
            for i in range(n)]


def _check_and_log(pending, scalars, bar, history, config, t0, seen, gbs, last_good,
                   waits):
    step, metrics = pending
    if callable(metrics):  # a row of a multi-step dispatch (metric_rows)
        metrics = metrics()
    loss = float(metrics["loss"])
    if not math.isfinite(loss):
        where = f"step {last_good}" if last_good else "none saved yet"
        raise NonFiniteLoss(f"loss is {loss} at step {step}; stopping. Last good checkpoint: "
                            f"{where}. Lower config.optim.lr or check the data.")
    if bar is not None:
        bar.update(1)
    if (step + 1) % config.train.log_every == 0:
        m = {k: float(v) for k, v in jax.device_get(metrics).items()}
        rate = seen * gbs / max(time.time() - t0, 1e-9)
        m["samples_per_s"] = rate
        now = time.time()  # since the last log: steps/s, and the share spent waiting for data
        m["steps_per_s"] = (seen - waits["seen"]) / max(now - waits["since"], 1e-9)
        m["data_wait_frac"] = waits["data_s"] / max(now - waits["since"], 1e-9)
        waits.update(data_s=0.0, since=now, seen=seen)
        scalars.write(step + 1, {f"train/{k}": v for k, v in m.items()})
        history.append(dict(step=step + 1, **m))
        if bar is not None:
            bar.set_postfix(loss=f"{m['loss']:.4f}", action=f"{m['action']:.4f}",
                            anchor=f"{m['anchor']:.4f}")


def main(argv=None):
    from absl import app, flags
    from ml_collections import config_flags

    config_flags.DEFINE_config_file("config", None, "config file (configs/<name>.py)",
                                    lock_config=True)
    flags.DEFINE_string("workdir", None, "run directory (resumed when it holds checkpoints)")
    flags.DEFINE_bool("verbose", False, "print the traceback of a refused run, not one line")
    flags.mark_flags_as_required(["config", "workdir"])

    def _main(rest):
        from posa_jax.cli import refuse_positional
        refuse_positional(rest)
        from absl import logging
        logging.set_verbosity(logging.WARNING)  # orbax logs every save at INFO
        compile_cache.enable()
        try:
            summary = train(flags.FLAGS.config, flags.FLAGS.workdir)
        except (ckpt_lib.WorkdirBusy, ckpt_lib.WorkdirUnwritable,
                ckpt_lib.CheckpointUnreadable, rlds.DatasetReadError) as err:  # one line
            if flags.FLAGS.verbose:
                raise
            print(f"[train] {err}", file=sys.stderr)
            sys.exit(3)
        except (ValueError, FileNotFoundError) as err:  # a refused config, path or dataset
            if flags.FLAGS.verbose:
                raise
            print(f"[train] {type(err).__name__}: {err}\n[train] (--verbose shows the "
                  "traceback)", file=sys.stderr)
            sys.exit(2)
        print(json.dumps(summary, indent=2))

    app.run(_main, argv=argv)


if __name__ == "__main__":
    main()
