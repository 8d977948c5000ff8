"""Convergence at a large batch against the reference batch, at the same epochs.

    python -m experiments.batch_parity --config configs/quickstart.py --data DATA \
        --epochs 24 --batches 64,256 [--reference 64] [--val_windows 1024] \
        [--config.<key>=<value> ...] [--out experiments/results/batch_parity.json]

Trains ``python -m posa_jax.train`` once per batch size on the same dataset for the same
epochs, with ``config.optim.reference_batch`` set to ``--reference``: each run keeps the
reference run's lr, warm-ups and EMA decay in samples (``posa_jax.train.scale_to_batch``).
The EMA weights' validation loss at the end, over the same first ``--val_windows`` validation
windows, is compared with the reference batch's: issue 30 asks for a gap under 5%.

Each run's own validation (``val``) uses batches of its training size. The sigmoid-contrastive
term of the anchor loss pairs the samples of a batch, so the same weights give another loss in
batches of another size (1.139 in batches of 256 against 1.107 in 64,
results/batch_parity_cpu_e24.json), and those numbers do not compare. The comparison is
``val_common``: every run's exported weights judged again on the same windows in batches of
``--val_batch`` (default: the reference batch). Runs go one after the other (a finished run's
workdir is reused, so a cut run resumes), and the JSON is written after each.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

from posa_jax.provenance import provenance


def run_one(args, batch: int, workdir: str, overrides: list[str]) -> dict:
    if args.val_windows % batch:
        raise SystemExit(f"--val_windows={args.val_windows} is not a multiple of batch {batch}:"
                         " every run must judge the same validation windows")
    cmd = [sys.executable, "-m", "posa_jax.train", "--config", args.config, "--workdir", workdir,
           f"--config.data.dir={args.data}", f"--config.train.num_epochs={args.epochs}",
           f"--config.train.batch_size={batch}",
           f"--config.optim.reference_batch={args.reference}",
           f"--config.train.val_batches={args.val_windows // batch}",
           "--config.train.val_every=1000000", "--config.train.checkpoint_every=1000000",
           *overrides]
    print("[batch_parity] " + " ".join(cmd[1:]), flush=True)
    t0 = time.time()
    log_path = os.path.join(workdir + ".log")
    with open(log_path, "a") as log:
        rc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT,
                            env=args.child_env).returncode
    if rc:
        raise SystemExit(f"[batch_parity] batch {batch} failed (rc {rc}); see {log_path}")
    with open(os.path.join(workdir, "train_history.json")) as f:
        history = json.load(f)
    val = [h for h in history if "val_loss" in h][-1]
    with open(os.path.join(workdir, "config.json")) as f:
        resolved = json.load(f)
    o = resolved["optim"]
    return dict(batch_size=batch, steps=val["step"], seconds=round(time.time() - t0, 1),
                lr=o["lr"], warmup_steps=o["warmup_steps"],
                anchor_warmup_steps=o["anchor_warmup_steps"],
                ema_decay=resolved["train"]["ema_decay"],
                val={k: v for k, v in val.items() if k != "step"})


def common_val(workdir: str, data: str, batch: int, windows: int) -> dict:
    """The exported (EMA) weights' validation loss and metrics over the first ``windows``
    validation windows in batches of ``batch``."""
    import types

    from jax.sharding import NamedSharding, PartitionSpec

    from posa_jax import checkpoint as ckpt_lib
    from posa_jax.loading import load_checkpoint
    from posa_jax.tokenizer import make_tokenizer
    from posa_jax.train import VAL_METRICS, build_model, data_mesh, evaluate_loss, open_data
    config, folder = load_checkpoint(workdir)
    config.data.dir = data
    tokenizer = make_tokenizer(config)
    model = build_model(config, tokenizer)
    _, params, _ = ckpt_lib.load_export(folder)
    _, loader = open_data(config, tokenizer, "val", False, batch)
    sharding = NamedSharding(data_mesh(), PartitionSpec("data"))
    loss, metrics = evaluate_loss(_val_with_parts(model),
                                  types.SimpleNamespace(eval_params=params), loader, sharding,
                                  windows // batch)
    return dict(val_loss=loss, batch=batch,
                **{f"val_{k}": metrics[k] for k in VAL_METRICS if k in metrics},
                parts={k: metrics[k] for k in LOSS_PARTS if k in metrics})


# the parts of the total loss (posa_jax.models.policy.compute_loss): action + lam * (alpha *
# focal + (1 - alpha) * contrastive + keypoint_weight * keypoint) + grasp_weight * grasp
LOSS_PARTS = ("action", "focal", "contrastive", "keypoint", "grasp", "anchor")


def _val_with_parts(model):
    """train.make_val_loss's (params, batch, i) -> (loss, metrics), the same rng key i (traced:
    one compile for every batch), with the loss's parts (``LOSS_PARTS``) among the metrics."""
    import jax

    from posa_jax.jit import nn_jit
    from posa_jax.models import policy as policy_lib
    from posa_jax.train import VAL_METRICS

    def parts(params, batch, i):
        loss, metrics = policy_lib.compute_loss(model, params, batch, jax.random.PRNGKey(i))
        return loss, {k: metrics[k] for k in VAL_METRICS + LOSS_PARTS if k in metrics}

    return nn_jit(parts)


def split_environments(environ) -> dict:
    """The trainings' environment: ``environ`` as the caller gave it. Then ``environ`` itself
    (this process's) stops JAX from preallocating most of a GPU. This process rejudges each
    run's export while the next run trains in a child. With the default preallocation it
    held 75% of the card (about 100 GiB of an H200), and the child's first allocations failed."""
    child = dict(environ)
    environ["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"
    return child


def main():
    child_env = split_environments(os.environ)   # before anything imports jax
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", required=True)
    ap.add_argument("--data", required=True, help="the TFDS data dir every run trains on")
    ap.add_argument("--epochs", type=float, required=True)
    ap.add_argument("--batches", default="64,256")
    ap.add_argument("--reference", type=int, default=64)
    ap.add_argument("--val_windows", type=int, default=1024)
    ap.add_argument("--val_batch", type=int, default=0,
                    help="batch of the common validation (default: --reference)")
    ap.add_argument("--workdir", default="runs/batch_parity")
    ap.add_argument("--out", default="experiments/results/batch_parity.json")
    args, overrides = ap.parse_known_args()
    args.child_env = child_env
    bad = [o for o in overrides if not o.startswith("--config.")]
    if bad:
        ap.error(f"unknown arguments {bad}: only --config.<key>=<value> overrides pass through")
    batches = [int(b) for b in args.batches.split(",")]
    if args.reference not in batches:
        ap.error(f"--batches {batches} must include the --reference batch {args.reference}")
    result = dict(question="at a larger batch, with lr, warm-ups and EMA decay kept in samples, "
                  "do the same epochs give a validation loss within 5% of the reference batch?",
                  config=args.config, epochs=args.epochs, reference_batch=args.reference,
                  val_windows=args.val_windows, overrides=overrides,
                  provenance=provenance(), runs={})
    os.makedirs(args.workdir, exist_ok=True)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    for b in [args.reference] + [b for b in batches if b != args.reference]:
        workdir = os.path.join(args.workdir, f"b{b}_e{args.epochs:g}")
        run = run_one(args, b, workdir, overrides)
        result["runs"][str(b)] = run      # written before the rejudging: a cut keeps the run
        write(result, args.out)
        print(f"[batch_parity] batch {b}: trained in {run['seconds']:.0f} s, val loss in its own "
              f"batches {run['val']['val_loss']:.4f}; rejudging in batches of "
              f"{args.val_batch or args.reference}", flush=True)
        t0 = time.time()
        run["val_common"] = common_val(workdir, args.data, args.val_batch or args.reference,
                                       args.val_windows)
        run["val_common_seconds"] = round(time.time() - t0, 1)
        ref = result["runs"].get(str(args.reference))
        for key in ref["val_common"]:
            if key.startswith("val_"):
                run[f"{key}_vs_reference"] = ratio(run["val_common"][key], ref["val_common"][key])
        run["parts_vs_reference"] = {k: ratio(v, ref["val_common"]["parts"][k])
                                     for k, v in run["val_common"]["parts"].items()}
        print(f"[batch_parity] batch {b}: {run['steps']} steps in {run['seconds']:.0f} s, "
              f"val loss in batches of {run['val_common']['batch']} "
              f"{run['val_common']['val_loss']:.4f} (x{run['val_loss_vs_reference']:.3f} of "
              f"batch {args.reference}); in its own batches {run['val']['val_loss']:.4f}",
              flush=True)
        write(result, args.out)
    print(f"[batch_parity] wrote {args.out}")


def ratio(value: float, reference: float):
    """value / reference, None where the reference is 0 (a loss part the config switches off)."""
    return value / reference if reference else None


def write(result: dict, path: str) -> None:
    with open(path, "w") as f:
        json.dump(result, f, indent=2)


if __name__ == "__main__":
    main()
