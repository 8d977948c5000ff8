"""Resumable train-then-evaluate runs for the paper-table experiments (shared by
``experiments/paper_tables.py`` and ``experiments/figures.py``).

Every policy variant is a named set of config overrides trained in its own workdir
``<runs>/<variant>`` through ``posa_jax.train.train`` (resumable) and evaluated through
``posa_jax.evaluate.evaluate``. A script call has a time ``Budget``: trainings get
``config.train.max_seconds`` from it (they checkpoint and stop), evaluations start only when
``eval_reserve`` seconds are left. What is finished is recorded on disk and skipped:

    <runs>/<variant>/experiment.json       overrides, dataset, per-call train seconds, finished
    <runs>/<variant>/eval/<cond>_t<N>.json  one evaluated cell (N trials per object)

so the same command, called again after a stop or a kill, goes on where it left off.
``OutOfTime`` is raised when the budget does not cover the next piece.
"""

from __future__ import annotations

import copy
import json
import math
import os
import time

import posa_jax  # noqa: F401  (XLA CPU flag before JAX starts)
from posa_jax.config import load_config_file

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

QUICK_CONFIG = os.path.join(ROOT, "configs", "quickstart.py")
GPU_CONFIG = os.path.join(ROOT, "configs", "sim_grasp.py")
MARKER = "experiment.json"


class OutOfTime(RuntimeError):
    """The call's time budget does not cover the next piece; call the same command again."""


# ----------------------------------------------------------------------------- configs
def quick_overrides() -> dict:
    """CPU-sized changes on top of configs/quickstart.py: a handful of steps and trials."""
    return {"train.num_epochs": 0.0, "train.num_steps": 30, "train.checkpoint_every": 30,
            "train.val_every": 30,
            "train.val_batches": 1, "train.log_every": 10, "optim.warmup_steps": 5,
            "optim.total_steps": 30, "optim.anchor_warmup_steps": 5, "eval.trials": 2,
            "eval.max_batch": 4, "eval.videos": 0, "sim.episode_length": 80}


def gpu_overrides() -> dict:
    """configs/sim_grasp.py as is, but eval batches of 300 envs: 100 trials x 6 objects (600,
    two batches) and the 3 unseen objects (300, one batch) share one compiled rollout."""
    return {"eval.max_batch": 300, "eval.videos": 0}


def set_path(config, dotted: str, value) -> None:
    """config.a.b = value for 'a.b' (KeyError naming the missing part)."""
    *parents, leaf = dotted.split(".")
    node = config
    for p in parents:
        if p not in node:
            raise KeyError(f"config has no section {p!r} (in {dotted!r})")
        node = node[p]
    if leaf not in node:
        raise KeyError(f"config has no key {dotted!r}")
    with node.unlocked() if hasattr(node, "unlocked") else _null():
        node[leaf] = type(node[leaf])(value) if isinstance(node[leaf], (bool, int, float)) \
            and not isinstance(value, type(node[leaf])) else value


class _null:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


def with_overrides(config, overrides: dict):
    """A deep copy of ``config`` with dotted ``overrides`` applied."""
    out = copy.deepcopy(config)
    for k, v in overrides.items():
        set_path(out, k, v)
    return out


def experiment_config(quick: bool, extra: dict | None = None):
    """The base config of an experiment: quickstart-sized (``quick``) or configs/sim_grasp.py."""
    base = load_config_file(QUICK_CONFIG if quick else GPU_CONFIG)
    over = dict(quick_overrides() if quick else gpu_overrides())
    over.update(extra or {})
    return with_overrides(base, over)


def default_runs_dir(quick: bool) -> str:
    return os.path.join("runs", "experiments_quick" if quick else "experiments")


# ----------------------------------------------------------------------------- budget
class Budget:
    """Wall-clock budget of one script call; 0 seconds = unlimited."""

    def __init__(self, seconds: float = 0.0):
        self.seconds, self.t0 = float(seconds), time.time()

    def left(self) -> float:
        return math.inf if self.seconds <= 0 else self.seconds - (time.time() - self.t0)

    def require(self, need: float, what: str) -> None:
        if self.left() < need:
            raise OutOfTime(f"{self.left():.0f} s left of the {self.seconds:.0f} s budget, "
                            f"{what} needs about {need:.0f} s; run the same command again")


# ----------------------------------------------------------------------------- data
def ensure_dataset(config) -> str:
    """The RLDS dataset ``config.data.dir/name``: reused when present, else generated with the
    config's ``generate`` section (the whole protocol in one call) and written."""
    from posa_jax.data import generate as gen, rlds
    data_dir, name = str(config.data.dir), str(config.data.name)
    if name in [p.split("/")[0] for p in rlds.available_datasets(data_dir)]:
        return rlds.dataset_path(data_dir, name)
    t0 = time.time()
    episodes, summary = gen.generate(config)
    path = gen.save_episodes(episodes, data_dir, name)
    print(f"[data] {summary['successes']}/{summary['attempted']} demos kept, "
          f"{time.time() - t0:.0f} s -> {path}", flush=True)
    return path


# ----------------------------------------------------------------------------- training
def read_marker(workdir: str) -> dict | None:
    p = os.path.join(workdir, MARKER)
    return json.load(open(p)) if os.path.isfile(p) else None


def write_marker(workdir: str, marker: dict) -> None:
    os.makedirs(workdir, exist_ok=True)
    tmp = os.path.join(workdir, MARKER + ".tmp")
    with open(tmp, "w") as f:
        json.dump(marker, f, indent=1)
    os.replace(tmp, os.path.join(workdir, MARKER))


def run_identity(config, overrides: dict) -> dict:
    """What must agree for a workdir to be resumed or reused."""
    return dict(overrides={k: v for k, v in sorted(overrides.items())},
                data=os.path.join(str(config.data.dir), str(config.data.name)),
                num_steps=int(config.train.num_steps))


def check_identity(marker: dict, ident: dict, workdir: str) -> None:
    old = {k: marker.get(k) for k in ident}
    if json.loads(json.dumps(old)) != json.loads(json.dumps(ident)):
        raise ValueError(f"{workdir} was made for {old}, not {ident}; use another --runs dir")


def train_variant(config, overrides: dict, workdir: str, budget: Budget,
                  min_seconds: float = 60.0, margin: float = 45.0) -> dict:
    """Trains (or resumes) one variant to ``config.train.num_steps``; skipped when finished.
    Raises ``OutOfTime`` when the budget stops it first (its checkpoint is kept)."""
    from posa_jax.train import train
    ident = run_identity(config, overrides)
    marker = read_marker(workdir)
    if marker is not None:
        check_identity(marker, ident, workdir)
        if marker.get("finished"):
            return marker
    marker = marker or dict(ident, calls=[], finished=False)
    budget.require(min_seconds, f"training {os.path.basename(workdir)}")
    cfg = copy.deepcopy(config)
    left = budget.left()
    with cfg.train.unlocked() if hasattr(cfg.train, "unlocked") else _null():
        cfg.train.max_seconds = 0 if math.isinf(left) else max(1, int(left - margin))
    summary = train(cfg, workdir, progress=False)
    marker["calls"].append(dict(seconds=summary["seconds"], steps=summary["steps"],
                                resumed_from=summary["resumed_from"]))
    marker["finished"] = bool(summary["finished"])
    marker["seconds"] = sum(c["seconds"] for c in marker["calls"])
    marker["steps_per_s"] = last_rate(workdir, int(cfg.train.batch_size))
    write_marker(workdir, marker)
    print(f"[train] {os.path.basename(workdir)}: step {summary['steps']}"
          f"/{ident['num_steps']} ({summary['seconds']:.0f} s this call)", flush=True)
    if not marker["finished"]:
        raise OutOfTime(f"training {workdir} stopped at step {summary['steps']}; run the same "
                        f"command again to continue")
    return marker


def last_rate(workdir: str, batch_size: int) -> float | None:
    """Steps per second of the last logged training step (train_history.json)."""
    p = os.path.join(workdir, "train_history.json")
    if not os.path.isfile(p):
        return None
    rates = [h["samples_per_s"] for h in json.load(open(p)) if "samples_per_s" in h]
    return rates[-1] / batch_size if rates else None


# ----------------------------------------------------------------------------- evaluation
def cell_path(workdir: str, condition: str, trials: int) -> str:
    return os.path.join(workdir, "eval", f"{condition}_t{trials}.json")


def evaluate_variant(config, workdir: str, conditions, trials: int, budget: Budget,
                     reserve: float = 0.0, group: int = 0) -> dict:
    """{condition: cell} for one trained variant; cells on disk are reused, the missing ones
    are evaluated by ``evaluate`` calls of ``group`` conditions each (0: all in one call, one
    compiled rollout; smaller groups recompile but save their cells sooner)."""
    from posa_jax.evaluate import evaluate
    cells, missing = {}, []
    for c in conditions:
        p = cell_path(workdir, c, trials)
        if os.path.isfile(p):
            cells[c] = json.load(open(p))
        else:
            missing.append(c)
    size = group if group > 0 else max(len(missing), 1)
    for start in range(0, len(missing), size):
        part = missing[start:start + size]
        budget.require(reserve, f"evaluating {os.path.basename(workdir)} on {part}")
        out = os.path.join(workdir, "eval", "last_call")
        res = evaluate(config, [workdir], list(part), int(trials), out, videos=0)
        (got,) = res["policies"].values()
        for c in part:
            p = cell_path(workdir, c, trials)
            with open(p + ".tmp", "w") as f:
                json.dump(got[c], f)
            os.replace(p + ".tmp", p)
            cells[c] = got[c]
    return cells


def run_variants(config, variants: dict, runs_dir: str, conditions, budget: Budget,
                 eval_reserve: float = 0.0, configs: dict | None = None,
                 eval_group: int = 0) -> tuple[dict, dict]:
    """Trains then evaluates each ``variants[name] = overrides`` (in order; each training is
    done before any evaluation so a time-out never leaves a half-trained table).
    ``configs[name]``: a per-variant base config (e.g. another dataset). Returns (results dict
    in ``evaluate``'s format, {name: training marker})."""
    configs = configs or {}
    trials = int(config.eval.trials)
    markers = {}
    for name, over in variants.items():
        cfg = with_overrides(configs.get(name, config), over)
        markers[name] = train_variant(cfg, over, os.path.join(runs_dir, name), budget)
    results = dict(meta=dict(conditions=list(conditions), trials_per_object=trials,
                             replan_every=int(config.eval.replan_every),
                             episode_length=int(config.sim.episode_length)), policies={})
    for name, over in variants.items():
        cfg = with_overrides(configs.get(name, config), over)
        results["policies"][name] = evaluate_variant(cfg, os.path.join(runs_dir, name),
                                                     conditions, trials, budget, eval_reserve,
                                                     eval_group)
    return results, markers


def parse_seeds(spec: str, base_seed: int = 0) -> list[int]:
    """Training seeds from ``--seeds``: a count N (the N seeds from ``base_seed`` on) or a
    comma-separated list ("0,3")."""
    try:
        if "," in spec:
            seeds = [int(s) for s in spec.split(",") if s.strip()]
        else:
            seeds = list(range(base_seed, base_seed + int(spec)))
    except ValueError:
        raise ValueError(f"--seeds {spec!r}: give a count (3) or a comma list (0,1,2)") from None
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise ValueError(f"--seeds {spec!r}: need at least one seed, distinct and >= 0")
    return seeds


def seeded(variants: dict, seeds, base_seed: int = 0) -> tuple[dict, dict]:
    """Every variant once per training seed (``config.seed``): ({run: overrides},
    {variant: [run, ...]}). The run with the config's own seed keeps the variant's name and
    overrides, so workdirs trained before seeds were asked for are reused; any other seed s
    trains ``<variant>_s<s>`` with ``seed: s`` added to the overrides."""
    out, groups = {}, {}
    for name, over in variants.items():
        groups[name] = []
        for s in seeds:
            run = name if s == base_seed else f"{name}_s{s}"
            out[run] = dict(over) if s == base_seed else {**over, "seed": int(s)}
            groups[name].append(run)
    return out, groups


# ----------------------------------------------------------------------------- data subsets
class _Episodes:
    """Lazy sequence over (split dataset, index) pairs: decoded on access."""

    def __init__(self, refs):
        self.refs = list(refs)

    def __len__(self):
        return len(self.refs)

    def __getitem__(self, j):
        ds, i = self.refs[j]
        return ds[i]


def balanced_order(meta: list[dict]) -> dict[str, list[int]]:
    """{object: episode indices} ordered so that every prefix spreads over the grid cells:
    by (rank of the demo inside its cell by seed, cell). The first 25 k of an object's list are
    its first k demos of every cell (when none failed)."""
    by_obj: dict[str, list[int]] = {}
    for i, m in enumerate(meta):
        by_obj.setdefault(m["object"], []).append(i)
    out = {}
    for obj, idx in by_obj.items():
        rank, seen = {}, {}
        for i in sorted(idx, key=lambda i: meta[i]["seed"]):
            cell = meta[i]["grid_cell"]
            rank[i] = seen.get(cell, 0)
            seen[cell] = rank[i] + 1
        out[obj] = sorted(idx, key=lambda i: (rank[i], meta[i]["grid_cell"], meta[i]["seed"]))
    return out


def subset_dataset(data_dir: str, name: str, per_object: int) -> tuple[str, dict]:
    """Writes the first ``per_object`` demos of every object (``balanced_order``, train and val
    episodes pooled, then split 90/10 again) as the RLDS dataset ``<name>_n<per_object>`` in the
    same data dir; reused when present. Returns (dataset name, {object: count}); the name is
    ``name`` itself when the subset would hold every episode."""
    from posa_jax.data import rlds
    train_ds = rlds.load_dataset(data_dir, name, "train")
    splits = [train_ds] + ([rlds.load_dataset(data_dir, name, "val")]
                           if "val" in train_ds.info.splits else [])
    refs, meta = [], []
    for ds in splits:
        for i in range(len(ds)):
            refs.append((ds, i))
            meta.append(ds[i]["episode_metadata"])
    order = balanced_order(meta)
    keep = {o: idx[:per_object] for o, idx in order.items()}
    counts = {o: len(v) for o, v in keep.items()}
    if all(len(keep[o]) == len(order[o]) for o in order):
        return name, counts
    sub = f"{name}_n{per_object}"
    if sub not in [p.split("/")[0] for p in rlds.available_datasets(data_dir)]:
        chosen = sorted(i for v in keep.values() for i in v)
        rlds.write_episodes(_Episodes(refs[i] for i in chosen), data_dir, name=sub)
        print(f"[data] wrote {sub}: {counts}", flush=True)
    return sub, counts


def mirror_records(runs_dir: str, dest: str) -> int:
    """Copies the small records of every variant (experiment.json, train_history.json, the
    evaluated cells) to ``dest/<variant>/...``; copied back into a runs dir they let a later
    call skip the finished work without the checkpoints. Returns the number of files."""
    import shutil
    n = 0
    if not os.path.isdir(runs_dir):
        return n
    for variant in sorted(os.listdir(runs_dir)):
        src = os.path.join(runs_dir, variant)
        files = [MARKER, "train_history.json"]
        if os.path.isdir(os.path.join(src, "eval")):
            files += [os.path.join("eval", f) for f in os.listdir(os.path.join(src, "eval"))
                      if f.endswith(".json")]
        for f in files:
            if os.path.isfile(os.path.join(src, f)):
                os.makedirs(os.path.dirname(os.path.join(dest, variant, f)), exist_ok=True)
                shutil.copy2(os.path.join(src, f), os.path.join(dest, variant, f))
                n += 1
    return n
