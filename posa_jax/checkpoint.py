"""Checkpoints with orbax: the run's state, its data position, its config and its statistics.

Layout of a workdir::

    .lock                    held (flock) by the training that owns the workdir; it names
                             that process (pid, host, start time)
    config.json              the resolved run config (written once; a resume must match it)
    norm_stats.json          the dataset's normalisation statistics (copied at start; a resume
                             must match them)
    checkpoints/<step>/      last ``keep`` train states: params, optimizer, step, rng, and the
                             data iterator position (``data``) and scalars (``meta``)
    best/<step>/             params of the best validation loss so far
    export/                  params-only export for inference (+ config.json, norm_stats.json)

Orbax writes each step into a temporary folder and renames it when complete, so a save that
crashed half-way is never listed and never restored: the previous complete step is.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import shutil
import socket
import sys
import time
from typing import Any

import jax
import ml_collections
import orbax.checkpoint as ocp

from posa_jax.config import ATTENTION_MODULES

# Config sections that define the parameter tree and the data layout: a checkpoint can only be
# resumed or loaded by a config that agrees on them.
ARCH_SECTIONS = ("model",)
# model keys that leave the parameters as they are: free to change on a resume
# (how it is computed, not what)
ARCH_FREE = ("model.scan_layers", "model.fused_qkv", "model.token_multiple") + tuple(
    f"model.{m}.attention_impl" for m in ATTENTION_MODULES)
# keys outside the model that fix the checkpoint's layout -> the value a saved config without
# the key was trained with
LAYOUT_KEYS = {"optim.flat": False}


def write_json(path: str, obj: Any) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2, sort_keys=True)
    os.replace(tmp, path)


def read_json(path: str) -> Any:
    with open(path) as f:
        return json.load(f)


def config_to_dict(config: ml_collections.ConfigDict) -> dict:
    return json.loads(config.to_json_best_effort())


_MISSING = "<missing>"


def _lookup(tree: dict, dotted: str, missing: Any) -> Any:
    """``tree[a][b]...`` for ``dotted`` "a.b...", or ``missing`` where the path ends."""
    for part in dotted.split("."):
        if not isinstance(tree, dict) or part not in tree:
            return missing
        tree = tree[part]
    return tree


def config_diffs(saved: dict, now: dict, prefix: str = "") -> list[str]:
    """'key: checkpoint X vs config Y' for every leaf that differs between two config dicts. A
    key missing from the saved config (made before the key existed) that the new config
    leaves at the schema default (``posa_jax.config.base_config``) is not a difference: the
    old code behaved as that default."""
    from posa_jax.config import base_config
    defaults = config_to_dict(base_config())
    diffs = []

    def walk(a, b, prefix):
        for k in sorted(set(a) | set(b)):
            x, y = a.get(k, _MISSING), b.get(k, _MISSING)
            if isinstance(x, dict) and isinstance(y, dict):
                walk(x, y, f"{prefix}{k}.")
            elif x != y and not (x == _MISSING and y == _lookup(defaults, f"{prefix}{k}",
                                                                 _MISSING)):
                diffs.append(f"{prefix}{k}: checkpoint {x!r} vs config {y!r}")

    walk(saved, now, prefix)
    return diffs


def check_same_architecture(saved: dict, config: ml_collections.ConfigDict, where: str) -> None:
    """ValueError listing the keys that differ between a saved config and ``config`` and that
    a checkpoint cannot survive: the model's (but ``ARCH_FREE``) and ``LAYOUT_KEYS``."""
    now = config_to_dict(config)
    diffs = [d for section in ARCH_SECTIONS
             for d in config_diffs(saved.get(section, {}), now.get(section, {}), f"{section}.")
             if not d.startswith(tuple(f"{k}:" for k in ARCH_FREE))]
    for key, before in LAYOUT_KEYS.items():
        x, y = _lookup(saved, key, before), _lookup(now, key, _MISSING)
        if x != y:
            diffs.append(f"{key}: checkpoint {x!r} vs config {y!r} (the optimizer state's "
                         f"layout; resume with --config.{key}={x!r})")
    if diffs:
        raise ValueError(f"the checkpoint in {where} was made with an incompatible config:\n  "
                         + "\n  ".join(diffs) + "\nuse the config it was trained with, or a new "
                         "--workdir")


class CheckpointUnreadable(RuntimeError):
    """A checkpoint step cannot be restored (and the caller asked not to fall back)."""


class WorkdirBusy(RuntimeError):
    """Another training holds the workdir's lock."""


class WorkdirLock:
    """One owner per workdir: an exclusive ``fcntl.flock`` on ``<workdir>/.lock``, taken
    before anything else is written and held until ``release`` (or the process ends: the kernel
    drops the lock of a dead process, so a stale lock file never blocks). The file names the
    holder (pid, host, start time) for the message a second run gets."""

    def __init__(self, workdir: str):
        self.workdir = os.path.abspath(workdir)
        self.path = os.path.join(self.workdir, ".lock")
        self.fd = None

    def acquire(self) -> "WorkdirLock":
        os.makedirs(self.workdir, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 4096).decode(errors="replace").strip() or "an unknown process"
            os.close(fd)
            raise WorkdirBusy(f"{self.workdir} is in use by another training ({holder}); wait "
                              "for it to end or stop it, or train in another --workdir") from None
        os.ftruncate(fd, 0)
        os.write(fd, (f"pid {os.getpid()} on host {socket.gethostname()}, since "
                      f"{time.strftime('%Y-%m-%d %H:%M:%S')}\n").encode())
        self.fd = fd
        return self

    def release(self) -> None:
        if self.fd is not None:
            fcntl.flock(self.fd, fcntl.LOCK_UN)
            os.close(self.fd)
            self.fd = None

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()


class WorkdirUnwritable(RuntimeError):
    """The workdir cannot take a checkpoint (no write access, or too little free space)."""


def check_writable(workdir: str, need_bytes: int) -> None:
    """Before the first step: every folder a run writes (the workdir, ``checkpoints/``,
    ``best/``, ``export``'s parent) accepts a file, and the disk has ``need_bytes`` free.
    ``WorkdirUnwritable`` names the folder and the fix; nothing is left behind."""
    for sub in ("", "checkpoints", "best"):
        d = os.path.join(workdir, sub)
        probe = os.path.join(d, f".write-probe-{os.getpid()}")
        try:
            os.makedirs(d, exist_ok=True)
            with open(probe, "w") as f:
                f.write("ok")
            os.remove(probe)
        except OSError as err:
            raise WorkdirUnwritable(f"cannot write in {d} ({err.strerror}); checkpoints would be "
                                    "lost. Fix its permissions or train in another --workdir"
                                    ) from None
    free = shutil.disk_usage(workdir).free
    if free < need_bytes:
        raise WorkdirUnwritable(f"only {free / 2**20:.0f} MiB free on the disk of {workdir}; "
                                f"this run's checkpoints need about {need_bytes / 2**20:.0f} "
                                "MiB. Free some space or train in another --workdir")


def check_workdir(workdir: str, config: ml_collections.ConfigDict, stats: dict) -> list[str]:
    """On an existing workdir, check its config (model keys must match) and its statistics
    (the same as ``stats``: its checkpoints normalise with them), and return the other keys
    that changed (loss, optim, train, data...; a resumed run goes on with the new values, so
    the trainer prints them). Writes nothing."""
    cfg_path = os.path.join(workdir, "config.json")
    stats_path = os.path.join(workdir, "norm_stats.json")
    changed = []
    if os.path.exists(cfg_path):
        saved = read_json(cfg_path)
        check_same_architecture(saved, config, workdir)
        rest = lambda d: {k: v for k, v in d.items() if k not in ARCH_SECTIONS}  # noqa: E731
        changed = config_diffs(rest(saved), rest(config_to_dict(config)))
    if os.path.exists(stats_path) and read_json(stats_path) != json.loads(json.dumps(stats)):
        raise ValueError(
            f"the dataset's statistics differ from {stats_path}, those of the data this workdir "
            "was trained on (its checkpoints normalise states and actions with them); resume "
            "on that dataset (config.data.dir / data.name), or use a new --workdir")
    return changed


def write_run_files(workdir: str, config: ml_collections.ConfigDict, stats: dict) -> None:
    """config.json and norm_stats.json of the run (after its restore has succeeded)."""
    os.makedirs(workdir, exist_ok=True)
    write_json(os.path.join(workdir, "config.json"), config_to_dict(config))
    write_json(os.path.join(workdir, "norm_stats.json"), stats)


def prepare_workdir(workdir: str, config: ml_collections.ConfigDict, stats: dict) -> list[str]:
    """``check_workdir`` then ``write_run_files`` (for callers that restore nothing)."""
    os.makedirs(workdir, exist_ok=True)
    changed = check_workdir(workdir, config, stats)
    write_run_files(workdir, config, stats)
    return changed


class RunCheckpoints:
    """The last ``keep`` full states plus the best params by validation loss."""

    def __init__(self, workdir: str, keep: int = 3, async_save: bool = True):
        self.workdir = os.path.abspath(workdir)
        self.unreadable_steps: set[int] = set()
        opts = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True,
                                            enable_async_checkpointing=async_save)
        self.manager = ocp.CheckpointManager(os.path.join(self.workdir, "checkpoints"),
                                             options=opts, item_names=("state", "data", "meta"))
        best = ocp.CheckpointManagerOptions(max_to_keep=1, create=True, best_fn=lambda m: m[
            "val_loss"], best_mode="min", enable_async_checkpointing=False)
        self.best = ocp.CheckpointManager(os.path.join(self.workdir, "best"), options=best,
                                          item_names=("params",))

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def save(self, step: int, state, data_position: dict, meta: dict) -> None:
        self.manager.save(step, args=ocp.args.Composite(
            state=ocp.args.StandardSave(state), data=ocp.args.JsonSave(data_position),
            meta=ocp.args.JsonSave(meta)))

    def save_best(self, step: int, params, val_loss: float) -> None:
        self.best.save(step, args=ocp.args.Composite(params=ocp.args.StandardSave(params)),
                       metrics={"val_loss": float(val_loss)})

    def restore_latest(self, like_state, strict: bool = False, log=print):
        """The newest readable checkpoint: (step, state, data position, meta), or None when
        there is none. An unreadable step gets one line (which step, why, how to move it
        aside) and the next older one is tried; with ``strict`` the first unreadable step
        raises ``CheckpointUnreadable`` instead. Unreadable steps are left on disk as they
        are (``unreadable_steps`` lists them: saves skip them). Leftover temporary folders of
        interrupted saves are reported and removed."""
        self.clean_tmp(log)
        self.unreadable_steps = set()
        _drop_closed_loop_callbacks()  # an aborted read's aftermath, which outlives this call
        for step in sorted(self.manager.all_steps(), reverse=True):
            try:
                return (step, *self.restore(step, like_state))
            except Exception as err:  # orbax/tensorstore raise many kinds
                where = os.path.join(self.workdir, "checkpoints", str(step))
                why = _first_line(err)
                move = f"mv {where} {where}.unreadable"
                if strict:
                    raise CheckpointUnreadable(
                        f"checkpoint step {step} in {where} is unreadable ({why}); move it "
                        f"aside to resume from the one before: {move}") from None
                log(f"[train] checkpoint step {step} is unreadable ({type(err).__name__}: "
                    f"{why}); trying the one before (it stays in {where}; to drop it: {move})")
                self.unreadable_steps.add(step)
        return None

    def clean_tmp(self, log=print) -> None:
        """Remove the temporary folders that interrupted saves left behind."""
        for root in (os.path.join(self.workdir, "checkpoints"), os.path.join(self.workdir,
                                                                             "best")):
            if not os.path.isdir(root):
                continue
            for name in sorted(os.listdir(root)):
                if ".orbax-checkpoint-tmp" in name:
                    log(f"[train] removing {os.path.join(root, name)}, left by an interrupted "
                        "save")
                    shutil.rmtree(os.path.join(root, name), ignore_errors=True)

    def restore(self, step: int, like_state):
        """Restore the state at ``step`` onto the shardings and dtypes of ``like_state``."""
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like_state)
        out = self.manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract), data=ocp.args.JsonRestore(),
            meta=ocp.args.JsonRestore()))
        return out["state"], out["data"], out["meta"]

    def wait(self) -> None:
        self.manager.wait_until_finished()
        self.best.wait_until_finished()

    def close(self) -> None:
        self.manager.close()
        self.best.close()


def _first_line(err: Exception) -> str:
    """The first line of an error, without TensorStore's trailing 'See full details: <bound
    method ...>', at most 200 characters."""
    text = str(err).strip()
    if not text:
        return type(err).__name__
    return text.splitlines()[0].split(" See full TensorStore details")[0][:200]


def _drop_closed_loop_callbacks() -> None:
    """Silence the aftermath of an aborted restore, and only that: orbax's event loop closes
    on the first failed read while TensorStore still finishes the others, and each of those
    callbacks reaches ``sys.unraisablehook`` as RuntimeError('Event loop is closed'); the
    read coroutines that failed too reach it when they are collected. Each would print a
    traceback on stderr after the one line that names the step. Other unraisable errors
    still go to the previous hook."""
    previous = sys.unraisablehook
    if getattr(previous, "_posa_closed_loop_filter", False):
        return

    def hook(unraisable):
        exc = unraisable.exc_value
        if isinstance(exc, RuntimeError) and str(exc) == "Event loop is closed":
            return
        code = getattr(unraisable.object, "cr_code", None)  # a collected coroutine
        if getattr(code, "co_name", "") == "_read_array_index_and_device_put":
            return
        previous(unraisable)

    hook._posa_closed_loop_filter = True
    sys.unraisablehook = hook
    logging.getLogger("asyncio").addFilter(_drop_unretrieved_read_errors)


def _drop_unretrieved_read_errors(record) -> bool:
    """asyncio's 'exception was never retrieved' for the reads of an unreadable checkpoint
    (already reported in one line); every other asyncio record passes."""
    text = record.getMessage()
    return not ("exception was never retrieved" in text
                and ("error while reading array index" in text or "in OCDBT database" in text))


def export_params(workdir: str, params) -> str:
    """Params-only export beside copies of config.json and norm_stats.json."""
    out = os.path.join(os.path.abspath(workdir), "export")
    tmp = out + ".tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    with ocp.StandardCheckpointer() as ckpt:
        ckpt.save(os.path.join(tmp, "params"), params)
    for name in ("config.json", "norm_stats.json"):
        shutil.copy(os.path.join(workdir, name), os.path.join(tmp, name))
    shutil.rmtree(out, ignore_errors=True)
    os.replace(tmp, out)
    return out


def load_export(path: str, like_params=None):
    """(config dict, params, stats) from an ``export`` folder or a workdir holding one. Without
    ``like_params`` the tree is restored as saved (numpy on the host)."""
    path = os.path.abspath(path)
    if os.path.isdir(os.path.join(path, "export")):
        path = os.path.join(path, "export")
    if not os.path.isdir(os.path.join(path, "params")):
        raise FileNotFoundError(f"{path} holds no exported params (expected {path}/params); pass "
                                "a workdir trained by `python -m posa_jax.train` or its export/")
    config = read_json(os.path.join(path, "config.json"))
    stats = read_json(os.path.join(path, "norm_stats.json"))
    with ocp.StandardCheckpointer() as ckpt:
        if like_params is None:
            params = ckpt.restore(os.path.join(path, "params"))
        else:
            abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like_params)
            params = ckpt.restore(os.path.join(path, "params"), abstract)
    return config, params, stats
