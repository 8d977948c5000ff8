"""The paper's tables 1, 3, 4 and 5, reproduced in the simulated grasp world.

    python -m experiments.paper_tables table1 --quick        # CPU, a few minutes
    python -m experiments.paper_tables table1                # one GPU, configs/sim_grasp.py
    python -m experiments.paper_tables all [--budget 540] [--runs runs/experiments]

Tables (rows are policy variants, each a set of config overrides, see ``VARIANTS``):
  table1  PosA vs the uniform-perception baseline (refine "none", no anchor loss) vs a plain
          flow-matching policy without the DINOv2 refine (CLIP tokens, refine "none", no anchor
          loss), all on the same dataset, over the five evaluation conditions.
  table3  efficiency of the table-1 policies: training time to the config's step count,
          inference ms per call and per action, action steps per successful task (basic),
          total time per task.
  table4  ablations: full, no anchor loss, no contrastive loss, no end-effector branch.
  table5  data efficiency: PosA trained on 50 / 100 / 200 demos per object. Decision: subsets
          of ONE generated dataset (not separate generations), written as their own RLDS
          datasets ``<name>_n<k>`` beside it; an object's first k demos are taken spread over
          the 25 grid cells (k / 25 per cell), so the subsets are nested and keep the
          protocol's layout. Train and val episodes are pooled before subsetting and split
          90/10 again; the largest subset is the full dataset and reuses the table-1 run.

Training seeds (``--seeds``, default 3 on GPU, 1 with --quick): every variant is trained once
per seed (``config.seed``); the config's own seed trains in ``<runs>/<variant>``, any other seed
s in ``<runs>/<variant>_s<s>``. A table's cells pool the episodes of a variant's seeds and show
the range of the per-seed rates; a second table lists each seed's run. A difference is marked
only when the episode intervals and the seed ranges are both disjoint (see ``tables``).

Workdirs are shared between tables (``posa`` is table 1's PosA, table 4's full model and table
5's 200). Every call is resumable: finished trainings and evaluated cells are skipped; when the
``--budget`` (seconds, default 540 on GPU, unlimited with --quick) runs out, the running
training checkpoints and the script exits with status 3: run the same command again (an
evaluation starts only with ``--eval-reserve`` seconds left; if one variant's evaluation alone
outlasts a call, ``--eval-group 1`` evaluates and saves one condition at a time). Data is
generated once per dataset (``config.data.dir``), and reused. Outputs:
``experiments/results/<table>/`` (``--quick``: ``experiments/results/quick/<table>/``),
``<table>.json`` and ``<table>.md`` (``--out`` elsewhere, e.g. a folder that comes back from
the GPU machine; ``--mirror DIR`` copies the small run records, markers and evaluated cells,
there too: copied back into ``--runs`` they let a fresh machine skip the finished work);
every success cell carries its trial count and 95% Wilson
interval, and ``*`` marks a difference from the first row whose intervals do not overlap.
"""

from __future__ import annotations

import argparse
import os
import sys


from posa_jax import runs  # noqa: E402  (sets up the import path and the XLA flag)
from posa_jax import tables  # noqa: E402

from posa_jax.sim import scene as scene_lib  # noqa: E402

ALL_CONDITIONS = list(scene_lib.CONDITIONS)
NO_ANCHOR = {"loss.use_anchor_loss": False}
VARIANTS = {
    "table1": {"posa": {},
               "uniform": {"model.refine": "none", **NO_ANCHOR},
               "plain_flow": {"model.vision_backbone": "clip", "model.refine": "none",
                              **NO_ANCHOR}},
    "table4": {"posa": {}, "no_anchor_loss": dict(NO_ANCHOR),
               "no_contrastive": {"loss.use_contrastive": False},
               "no_end_branch": {"loss.use_end_branch": False}},
}
VARIANTS["table3"] = VARIANTS["table1"]
LABELS = {"posa": "PosA (ours)", "uniform": "uniform perception", "plain_flow":
          "plain flow (CLIP, no refine)", "no_anchor_loss": "w/o anchor loss",
          "no_contrastive": "w/o contrastive loss", "no_end_branch": "w/o end-effector branch"}
DEFAULT_CONDITIONS = {"table1": ALL_CONDITIONS, "table3": ["basic"], "table4": ALL_CONDITIONS,
                      "table5": ["basic"]}
DATA_SIZES = (50, 100, 200)
QUICK_DATA_SIZES = (6, 12, 25)   # the quickstart dataset has one demo per cell
EXIT_CALL_AGAIN = 3


def _run(cfg, variants, args, budget, configs=None):
    """Trains and evaluates every variant once per seed of ``args.seeds``. Returns (results
    pooled over each variant's seeds, results per run, {run: training marker}, {variant:
    [run, ...]})."""
    base_seed = int(cfg.seed)
    per_run, groups = runs.seeded(variants, args.seeds, base_seed)
    configs = {r: (configs or {}).get(v, cfg) for v, rs in groups.items() for r in rs}
    res, markers = runs.run_variants(cfg, per_run, args.runs, args.conditions, budget,
                                     args.eval_reserve, configs, args.eval_group)
    return tables.pool_seeds(res, groups), res, markers, groups


def run_labels(groups: dict, seeds) -> dict:
    """{run: 'PosA (ours), seed 1'}: the per-seed rows' labels."""
    return {r: f"{LABELS.get(v, v)}, seed {s}" for v, rs in groups.items()
            for r, s in zip(rs, seeds)}


def _success(title: str, variants, cfg, args, budget):
    res, per_run, _, groups = _run(cfg, variants, args, budget)
    md = tables.success_table(res, title=title, labels=LABELS)
    if len(args.seeds) > 1:
        md += "\n" + tables.success_table(per_run, title=f"{title}: each training seed",
                                           labels=run_labels(groups, args.seeds), marks=False)
    return dict(res, seeds=list(args.seeds), runs=per_run["policies"], groups=groups), md


def table1(cfg, args, budget):
    return _success("Table 1 (sim): success rate by condition", VARIANTS["table1"], cfg, args,
                    budget)


def table4(cfg, args, budget):
    return _success("Table 4 (sim): ablations", VARIANTS["table4"], cfg, args, budget)


def table3(cfg, args, budget):
    """One row per training run (each seed its own: training time and inference are per run)."""
    _, res, markers, groups = _run(cfg, VARIANTS["table3"], args, budget)
    train = {n: dict(seconds=m.get("seconds"), steps=m.get("num_steps"),
                     steps_per_s=m.get("steps_per_s")) for n, m in markers.items()}
    cond = args.conditions[0]
    rows = tables.efficiency_rows(res, train, cond, float(cfg.sim.control_dt),
                                  int(cfg.eval.replan_every))
    labels = run_labels(groups, args.seeds) if len(args.seeds) > 1 else LABELS
    md = tables.efficiency_table({labels.get(k, k): v for k, v in rows.items()},
                                 title="Table 3 (sim): efficiency", condition=cond)
    return dict(res, efficiency=rows, seeds=list(args.seeds)), md


def table5(cfg, args, budget):
    runs.ensure_dataset(cfg)
    sizes = QUICK_DATA_SIZES if args.quick else DATA_SIZES
    variants, configs, rows, counts = {}, {}, {}, {}
    for n in sizes:
        name, counts[n] = runs.subset_dataset(str(cfg.data.dir), str(cfg.data.name), n)
        work = "posa" if name == str(cfg.data.name) else f"posa_n{n}"
        variants[work] = {}
        configs[work] = runs.with_overrides(cfg, {"data.name": name})
        rows[f"{n} demos per object"] = work
    res, per_run, _, groups = _run(cfg, variants, args, budget, configs)
    by_rows = dict(res, policies={r: res["policies"][w] for r, w in rows.items()},
                   demos_per_object={str(n): c for n, c in counts.items()}, workdirs=rows,
                   seeds=list(args.seeds), runs=per_run["policies"], groups=groups)
    # the most data is the reference row of the significance marks
    order = dict(reversed(list(by_rows["policies"].items())))
    md = tables.success_table(dict(by_rows, policies=order),
                              title="Table 5 (sim): PosA by demos per object", average=False)
    if len(args.seeds) > 1:
        md += "\n" + tables.success_table(per_run, title="Table 5 (sim): each training seed",
                                           labels=run_labels(groups, args.seeds),
                                           average=False, marks=False)
    md += "\nDemos per object actually kept (failed demos are dropped at generation): " + \
        "; ".join(f"{n}: {c}" for n, c in counts.items()) + "\n"
    return by_rows, md


BUILDERS = {"table1": table1, "table3": table3, "table4": table4, "table5": table5}


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("table", choices=[*BUILDERS, "all"])
    ap.add_argument("--quick", action="store_true", help="CPU-sized: quickstart config")
    ap.add_argument("--runs", default=None, help="workdirs (default runs/experiments[_quick])")
    ap.add_argument("--out", default=None, help="output dir (default experiments/results/...)")
    ap.add_argument("--budget", type=float, default=None,
                    help="seconds for this call (0 = unlimited; default 540, --quick 0)")
    ap.add_argument("--eval-reserve", type=float, default=None,
                    help="start an evaluation only with this many seconds left (default 180)")
    ap.add_argument("--eval-group", type=int, default=0,
                    help="conditions per evaluate call (0 = all in one; 1 if a call times out)")
    ap.add_argument("--conditions", default=None, help="comma-separated (default per table)")
    ap.add_argument("--trials", type=int, default=None, help="episodes per object per cell")
    ap.add_argument("--steps", type=int, default=None, help="training steps per variant")
    ap.add_argument("--data-dir", default=None, help="dataset folder (config.data.dir)")
    ap.add_argument("--seeds", default=None,
                    help="training seeds per variant: a count (from config.seed on) or a "
                         "comma list (default 3, --quick 1)")
    ap.add_argument("--mirror", default=None,
                    help="also copy the small run records here at the end of the call")
    return ap.parse_args(argv)


def build_config(args):
    extra = {}
    if args.trials:
        extra["eval.trials"] = args.trials
    if args.steps:
        extra.update({"train.num_steps": args.steps, "optim.total_steps": args.steps})
    if args.data_dir:
        extra["data.dir"] = args.data_dir
    return runs.experiment_config(args.quick, extra)


def run_table(table: str, args, cfg, budget) -> tuple[str, str]:
    targs = argparse.Namespace(**vars(args))
    targs.conditions = (args.conditions.split(",") if args.conditions
                        else DEFAULT_CONDITIONS[table])
    runs.ensure_dataset(cfg)
    payload, md = BUILDERS[table](cfg, targs, budget)
    payload.setdefault("meta", {})["mode"] = "quick" if args.quick else "gpu"
    root = args.out or os.path.join(runs.ROOT, "experiments", "results", *(["quick"] if args.quick else []))
    out = tables.write_outputs(os.path.join(root, table), table, payload, md)
    seed_plot(payload, os.path.join(root, table, f"{table}_seeds.png"))
    return out


def seed_plot(payload: dict, path: str) -> bool:
    """Each variant's success pooled over the table's conditions, per seed and over the seeds
    (``viz.seed_spread``); written only when the variants were trained with several seeds."""
    from posa_jax import viz
    avg = {LABELS.get(v, v): tables.pooled(list(cells.values()))
           for v, cells in payload["policies"].items() if cells}
    if not avg or not all(len(c.get("seeds", [])) > 1 for c in avg.values()):
        return False
    conds = ", ".join(payload.get("meta", {}).get("conditions", []))
    viz.seed_spread(avg, path, title=f"success over {conds}: per seed and pooled",
                    seed_names=[f"seed {s}" for s in payload.get("seeds", [])])
    return True


def main(argv=None) -> int:
    args = parse_args(argv)
    args.runs = args.runs or runs.default_runs_dir(args.quick)
    if args.budget is None:
        args.budget = 0.0 if args.quick else 540.0
    if args.eval_reserve is None:
        args.eval_reserve = 0.0 if args.quick else 180.0
    budget = runs.Budget(args.budget)
    cfg = build_config(args)
    try:
        args.seeds = runs.parse_seeds(args.seeds or ("1" if args.quick else "3"), int(cfg.seed))
    except ValueError as bad:
        print(f"paper_tables: {bad}", file=sys.stderr)
        return 2
    todo = list(BUILDERS) if args.table == "all" else [args.table]
    try:
        for t in todo:
            jp, mp = run_table(t, args, cfg, budget)
            print(open(mp).read())
            print(f"[{t}] wrote {jp} and {mp}", flush=True)
    except runs.OutOfTime as stop:
        print(f"[paper_tables] stopped: {stop}", flush=True)
        return EXIT_CALL_AGAIN
    finally:
        if args.mirror:
            n = runs.mirror_records(args.runs, args.mirror)
            print(f"[paper_tables] mirrored {n} record files to {args.mirror}", flush=True)
    return 0


if __name__ == "__main__":
    from absl import logging
    logging.set_verbosity(logging.WARNING)  # orbax logs every save at INFO
    sys.exit(main())
