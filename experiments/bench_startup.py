"""Time from ``python -m posa_jax.train`` to its first step: from an empty compile cache, then warm.

    python -m experiments.bench_startup --config configs/sim_grasp.py \
        [--config.train.batch_size=256 ...] [--runs 2] \
        [--out experiments/results/bench_startup.json]

Writes a synthetic RLDS dataset of the config's shapes (as ``experiments/bench_train.py``
does), then runs ``python -m posa_jax.train`` on it ``--runs`` times in fresh workdirs, one
after the other, all with one compile cache that starts empty (``--cache`` names another).
So the first run compiles everything, as on a fresh machine, and the later ones load the
programs as a second training on the same machine would. Each run trains ``--steps`` steps
(one checkpoint and one validation at the end). Per run the JSON keeps ``train``'s own
``first_step_seconds`` (from the process's start, imports included), its phases
(``startup_seconds``: data, params, state, restore, first batch, first step, each as seconds
since the previous one), where its compile time went (``startup_compiles``: tracing, lowering,
XLA's compiles and the cache's loads, ``posa_jax.compile_cache.CompileClock``) and the
process's wall time. Each run's stderr is kept beside ``--out`` (``<out>_run<i>.log``); run
with ``TF_CPP_MIN_LOG_LEVEL=0 TF_CPP_VMODULE=$XLA_TIMER_VMODULE`` (``posa_jax.profiling``) and
the JSON also sums XLA's own compile timers and HLO passes from it (``xla_log``). With
``--steps`` beyond a few log intervals (``config.train.log_every``) each run also keeps
``train``'s own loop rate, read from its ``train_history.json`` (``loop``).
``--config.<key>=<value>`` overrides reach every run (the JSON records them).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time

from absl import app, flags
from ml_collections import config_flags


def loop_rates(history: list[dict], batch_size: int) -> dict | None:
    """``train``'s own loop rate from its ``train_history.json`` rows: the median of the
    logged intervals' ``steps_per_s`` and ``data_wait_frac``, the first interval (the first
    dispatch's start) left out; None with fewer than two logged intervals."""
    rows = [h for h in history if "steps_per_s" in h][1:]
    if not rows:
        return None
    mid = sorted(h["steps_per_s"] for h in rows)[len(rows) // 2]
    waits = sorted(h["data_wait_frac"] for h in rows)
    return dict(intervals=len(rows), steps_per_s=mid, samples_per_s=mid * batch_size,
                data_wait_frac=waits[len(waits) // 2],
                steps_per_s_each=[round(h["steps_per_s"], 3) for h in rows])


def summary_of(stdout: str) -> dict | None:
    """The JSON summary that ``posa_jax.train`` prints last (None if there is none)."""
    lines = stdout.splitlines()
    starts = [i for i, line in enumerate(lines) if line == "{"]
    for i in reversed(starts):
        try:
            return json.loads("\n".join(lines[i:]))
        except json.JSONDecodeError:
            continue
    return None


def main(argv=None):
    argv = list(argv or sys.argv)
    config_flags.DEFINE_config_file("config", "configs/sim_grasp.py", "config file",
                                    lock_config=True)
    flags.DEFINE_string("out", "experiments/results/bench_startup.json", "JSON result")
    flags.DEFINE_integer("runs", 2, "trainings in a row: the first cold, the others warm")
    flags.DEFINE_integer("steps", 20, "training steps per run")
    flags.DEFINE_integer("episodes", 64, "synthetic episodes")
    flags.DEFINE_integer("length", 100, "steps per synthetic episode")
    flags.DEFINE_string("cache", None, "compile cache folder (default: a new empty one)")
    flags.DEFINE_integer("timeout", 600, "seconds allowed to each run")
    overrides = [a for a in argv[1:] if a.startswith("--config.")]
    app.run(lambda _: bench(flags.FLAGS, overrides), argv=argv)


def bench(args, overrides: list[str]):
    import posa_jax  # noqa: F401
    from posa_jax.data.synthetic import write_dataset
    from posa_jax.provenance import provenance
    from posa_jax.profiling import xla_compile_timers
    from posa_jax.train import compile_summary, startup_phases

    cfg = args.config
    config_file = config_flags.get_config_filename(args["config"])
    tmp = tempfile.mkdtemp(prefix="bench_startup_")
    cache = args.cache or os.path.join(tmp, "xla_cache")
    os.makedirs(cache, exist_ok=True)
    result = dict(config=config_file, overrides=overrides, steps=args.steps,
                  synthetic=dict(episodes=args.episodes, length=args.length),
                  cache_started_empty=not os.listdir(cache), provenance=provenance(),
                  runs=[])

    def save():
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)

    data = os.path.join(tmp, "data")
    result["dataset_seconds"] = write_dataset(data, cfg.data.name, args.episodes, args.length,
                                              cfg.model.image_size)
    save()
    n = args.steps
    schedule = [f"--config.data.dir={data}", "--config.train.num_epochs=0",
                f"--config.train.num_steps={n}", f"--config.optim.total_steps={n}",
                "--config.optim.warmup_steps=1", "--config.optim.anchor_warmup_steps=1",
                f"--config.train.checkpoint_every={n}", f"--config.train.val_every={n}",
                "--config.train.val_batches=1"]
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=cache, POSA_COMPILATION_CACHE="1")
    for i in range(args.runs):
        cmd = [sys.executable, "-m", "posa_jax.train", "--config", config_file,
               "--workdir", os.path.join(tmp, f"run{i}"), *schedule, *overrides]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True,
                              timeout=args.timeout)
        wall = time.perf_counter() - t0
        summary = summary_of(proc.stdout)
        log = f"{os.path.splitext(args.out)[0]}_run{i}.log"
        with open(log, "w") as f:
            f.write(proc.stderr)
        run = dict(cache="empty" if i == 0 and result["cache_started_empty"] else "warm",
                   returncode=proc.returncode, process_seconds=wall,
                   stderr=os.path.basename(log), xla_log=xla_compile_timers(proc.stderr))
        if summary is None:
            run["stderr_tail"] = proc.stderr[-3000:]
            result["runs"].append(run)
            save()
            raise SystemExit(f"[bench_startup] run {i} printed no summary (rc "
                             f"{proc.returncode}); its stderr's end is in {args.out}")
        history = os.path.join(tmp, f"run{i}", "train_history.json")
        if os.path.exists(history):
            with open(history) as f:
                run["loop"] = loop_rates(json.load(f), int(cfg.train.batch_size))
        run.update(first_step_seconds=summary["first_step_seconds"],
                   phases=startup_phases(summary["startup_seconds"]), loader=summary["loader"],
                   compiles=summary["startup_compiles"], traces=summary.get("traces"),
                   step_compile=summary.get("step_compile_seconds"))
        result["runs"].append(run)
        save()
        print(f"[bench_startup] run {i} ({run['cache']} cache): first step "
              f"{run['first_step_seconds']:.1f} s after the process started ("
              + ", ".join(f"{k} {v:.1f}" for k, v in run["phases"].items())
              + f"); process {wall:.1f} s; {compile_summary(run['compiles'])}; traces "
              f"{run['traces']}; the step " + ", ".join(
                  f"{k} at {v:.1f} s" for k, v in (run["step_compile"] or {}).items()),
              flush=True)
        if run.get("loop"):
            lp = run["loop"]
            print(f"[bench_startup]   the loop: {lp['steps_per_s']:.1f} steps/s "
                  f"({lp['samples_per_s']:.0f} samples/s), data wait "
                  f"{100 * lp['data_wait_frac']:.0f}%, the median of {lp['intervals']} logged "
                  "intervals", flush=True)
        timers = run["xla_log"]["timers"]
        if timers:
            print("[bench_startup]   XLA's timers: " + ", ".join(
                f"{k} {v['seconds']:.1f} s ({v['calls']}x)" for k, v in list(timers.items())[:8])
                + "; passes: " + ", ".join(f"{k} {v['seconds']:.1f} s" for k, v in
                                           list(run["xla_log"]["passes"].items())[:8]),
                flush=True)
    print(f"[bench_startup] wrote {args.out}")


if __name__ == "__main__":
    main()
