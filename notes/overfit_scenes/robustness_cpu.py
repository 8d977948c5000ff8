"""How robust the CPU seed runs are in their own training scenes, changed around the target:
distractors redrawn, held-out background, held-out lighting, held-out distractor objects.

    python -m notes.overfit_scenes.robustness_cpu --runs runs --data-dir runs/overfit_data \
        [--prefix t1_] [--variants posa,uniform,no_anchor_loss] [--seeds 0,1,2] [--changes all]

The CPU policies score 0% in unseen evaluation scenes, so the paper's conditions cannot tell
them apart there. Here each run is rolled out in the scenes of its training demos (23 demos x 4
flow-noise draws by default) with one thing changed and the target where the demo had it
(``posa_jax.diagnose --demo-scenes`` with ``--new-distractors`` / ``--demo-condition``). The
run ``<runs>/<prefix><variant>`` is seed 0 and ``<prefix><variant>_s<k>`` seed k, as
``paper_tables.py`` names them. A diagnosis whose JSON (``<run>_<change>.json`` beside the run)
exists is not run again, so the command resumes. It then writes ``<out>.json``, ``<out>.md``
and ``<out>.png``: per variant and change, pooled over the seeds with their range (``*``
against the first variant by the seed-aware rule of ``tables.mark_vs``), the episodes that
grasped and succeeded, where the first close came (at the target or at a distractor:
``close_nearest``), and how often the task map's peak in the first frame lies on the grasp
point (``posa_jax.diagnose.first_frame_anchors``, recorded by the diagnosis; the uniform
baseline's maps are untrained and unused, a reference for chance).

``--reference <earlier output>.json`` puts the variants of an earlier output first, from its
pooled and per-seed cells, so a new variant (say ``--variants hard_gate``) is marked against
them without their runs on disk.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))

from posa_jax import runs as runs_lib  # noqa: E402
from posa_jax import tables  # noqa: E402
from posa_jax import viz  # noqa: E402
from posa_jax.provenance import provenance  # noqa: E402

# change -> (file suffix, demo_trials keywords: the demo's scene under another condition and / or
# with its distractors redrawn)
CHANGES = {
    "training_scene": ("cl", {}),
    "new_distractors": ("nd1", dict(new_distractors=1)),
    "unseen_background": ("bg", dict(condition="unseen_background")),
    "unseen_lighting": ("li", dict(condition="unseen_lighting")),
    "unseen_distractors": ("dis", dict(condition="distractors", new_distractors=1)),
}
ON_TARGET, ON_DISTRACTOR = "first close at the target", "first close at a distractor"
MEASURES = ("grasped", "success", ON_TARGET, ON_DISTRACTOR)
TASK_HITS = "task map on the grasp point at t = 0"


def counts(diag: dict) -> dict:
    """{measure: (count, episodes)} of one ``posa_jax.diagnose`` JSON's demo-scene closed loop."""
    loop = diag["demo_scenes_closed_loop"]
    n = int(loop["episodes"])
    out = {"success": (round(loop["success_rate"] * n), n),
           "grasped": (round(loop["gripper"]["grasped_episodes"] * n), n)}
    near = loop.get("close_nearest")   # diagnoses from before it was recorded lack it
    if near and near["closes"]:
        out[ON_TARGET] = (near["target"], near["closes"])
        out[ON_DISTRACTOR] = (near["distractor"], near["closes"])
    return out


def cells(diags: dict, groups: dict, changes, measure: str) -> dict:
    """{variant: {change: cell pooled over the variant's runs, per-seed cells under 'seeds'}}
    for the runs and changes whose diagnosis is in ``diags[(run, change)]``."""
    out = {}
    for variant, names in groups.items():
        out[variant] = {}
        for ch in changes:
            if not all((r, ch) in diags and measure in counts(diags[r, ch]) for r in names):
                continue
            seeds = [dict(tables.pooled([dict(zip(("successes", "trials"),
                                                  counts(diags[r, ch])[measure]))]), run=r)
                     for r in names]
            out[variant][ch] = dict(tables.pooled(seeds), seeds=seeds)
    return out


def cli_args(change: dict) -> list:
    """``demo_trials`` keywords -> the ``posa_jax.diagnose`` arguments that ask for them."""
    return ((["--demo-condition", change["condition"]] if "condition" in change else [])
            + (["--new-distractors", str(change["new_distractors"])]
               if "new_distractors" in change else []))


def diagnose(run_dir: str, data_dir: str, change: dict, out: str, episodes: int,
             draws: int) -> float:
    """One ``posa_jax.diagnose`` closed loop in the run's demo scenes; returns its seconds."""
    cmd = [sys.executable, "-m", "posa_jax.diagnose", "--checkpoint", run_dir,
           "--data-dir", data_dir, "--split", "train", "--episodes", str(episodes),
           "--scenes", "0", "--demo-scenes", "--draws", str(draws), "--closed-loop-only",
           *cli_args(change), "--out", out]
    t0 = time.time()
    with open(os.path.splitext(out)[0] + ".log", "w") as log:
        rc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT).returncode
    if rc:
        raise SystemExit(f"posa_jax.diagnose failed (rc {rc}) for {run_dir}: see "
                         f"{os.path.splitext(out)[0]}.log")
    return time.time() - t0


def task_hits(anchors: dict, groups: dict, changes) -> dict:
    """{variant: {change: pooled task-map hits at t = 0, per-seed cells}}: how often the task
    map's peak lies within 1.5 patches of the grasp point (``anchor_scores``' hit rate), over
    the (first frame, camera) pairs where the grasp point is in view."""
    out = {}
    for variant, names in groups.items():
        out[variant] = {}
        for ch in changes:
            got = [anchors.get((r, ch), {}).get("task") for r in names]
            if not all(g and g.get("pairs") for g in got):
                continue
            seeds = [dict(tables.pooled([dict(trials=g["pairs"],
                                              successes=round(g["hit_rate"] * g["pairs"]))]),
                          run=r) for g, r in zip(got, names)]
            out[variant][ch] = dict(tables.pooled(seeds), seeds=seeds)
    return out


def training_summary(run_dir: str) -> dict | None:
    """The run's last validation loss and its mean anchor loss over the last tenth of the
    logged training steps (``train_history.json``), or None without a history."""
    path = os.path.join(run_dir, "train_history.json")
    if not os.path.exists(path):
        return None
    hist = json.load(open(path))
    logged = [e for e in hist if "anchor" in e]
    tail = logged[len(logged) - max(1, len(logged) // 10):]
    vals = [e["val_loss"] for e in hist if "val_loss" in e]
    return dict(steps=max((e["step"] for e in hist), default=0),
                val_loss=vals[-1] if vals else None,
                anchor_loss_last_tenth=sum(e["anchor"] for e in tail) / len(tail)
                if tail else None)


def load_reference(path: str, variants) -> dict:
    """An earlier output of this script, checked to share no variant with ``variants``."""
    if not os.path.exists(path):
        raise SystemExit(f"--reference {path}: no such file (an earlier output .json of "
                         f"this script)")
    ref = json.load(open(path))
    if "cells" not in ref or "runs" not in ref:
        raise SystemExit(f"--reference {path}: not an output of this script (no cells / runs)")
    both = sorted(set(ref["runs"]) & set(variants))
    if both:
        raise SystemExit(f"--reference {path} already holds variant(s) {both}: drop them from "
                         f"--variants, or leave --reference out to diagnose them again")
    return ref


def with_reference(ref_cells: dict, per_measure: dict) -> dict:
    """{measure: {variant: cells}} with the reference's variants first, then the new ones."""
    return {m: {**ref_cells.get(m, {}), **per_measure.get(m, {})}
            for m in dict.fromkeys([*ref_cells, *per_measure])}


def plot(per_measure: dict, changes, path: str, seed_names) -> None:
    """One panel per (measure, change), the variants side by side (``viz.seed_spread``): the
    changes are the columns (named on top), the measures the rows (named on the left)."""
    plt = viz._agg()
    fig, axes = plt.subplots(len(per_measure), len(changes), squeeze=False, sharey=True,
                             figsize=(2.3 * len(changes) + 0.8, 2.2 * len(per_measure) + 0.6))
    for i, (row, (measure, by_variant)) in enumerate(zip(axes, per_measure.items())):
        labelled = False   # the row's first drawn panel names the measure
        for j, (ax, ch) in enumerate(zip(row, changes)):
            cs = {v.replace("_", "\n"): c[ch] for v, c in by_variant.items() if ch in c}
            if not cs:   # not recorded for this change
                ax.axis("off")
                continue
            viz.seed_spread(cs, None, ax=ax, title=ch.replace("_", " ") if i == 0 else " ",
                            ylabel="" if labelled else measure.replace(" at ", "\nat "),
                            seed_names=seed_names)
            ax.tick_params(axis="x", labelsize=7)
            ax.tick_params(axis="y", labelleft=not labelled)
            ax.set_ylim(0, 1)
            labelled = True
            if (i, j) == (0, 0):
                ax.legend(fontsize=6, loc="lower right")
            else:
                ax.get_legend().remove()
    fig.suptitle("per training seed (dots, 95% CI) and pooled over seeds (grey band)",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", required=True, help="folder of the trained runs")
    ap.add_argument("--data-dir", required=True, help="the runs' training data")
    ap.add_argument("--prefix", default="t1_")
    ap.add_argument("--variants", default="posa,uniform,no_anchor_loss")
    ap.add_argument("--seeds", default="0,1,2", help="a count or a comma list")
    ap.add_argument("--changes", default="all", help=f"comma list of {', '.join(CHANGES)}")
    ap.add_argument("--episodes", type=int, default=23, help="training demos rolled out")
    ap.add_argument("--draws", type=int, default=4, help="flow-noise draws per demo scene")
    ap.add_argument("--reference", default=None,
                    help="an earlier output .json whose variants come first (module docstring)")
    ap.add_argument("--out", default=os.path.join(HERE, "robustness_cpu"))
    a = ap.parse_args(argv)
    changes = list(CHANGES) if a.changes == "all" else a.changes.split(",")
    bad = [c for c in changes if c not in CHANGES]
    if bad:
        ap.error(f"unknown change(s) {bad}; valid: {', '.join(CHANGES)} or all")
    try:
        seeds = runs_lib.parse_seeds(a.seeds)
    except ValueError as e:
        ap.error(str(e))
    variants = a.variants.split(",")
    ref = load_reference(a.reference, variants) if a.reference else None
    named = runs_lib.seeded({a.prefix + v: {} for v in variants}, seeds)[1]  # its naming rule
    groups = dict(zip(variants, named.values()))
    missing = [r for rs in groups.values() for r in rs
               if not os.path.isdir(os.path.join(a.runs, r))]
    if missing:
        ap.error(f"no trained run(s) {missing} under {a.runs}: train them first "
                 f"(experiments/paper_tables.py names them so) or pass --variants / --seeds")
    diags, seconds = {}, {}
    todo = [(r, ch) for ch in changes for rs in groups.values() for r in rs]  # change by change
    for i, (r, ch) in enumerate(todo):
        path = os.path.join(a.runs, f"{r}_{CHANGES[ch][0]}.json")
        if not os.path.exists(path):
            print(f"[{i + 1}/{len(todo)}] {r}: {ch} ...", flush=True)
            seconds[f"{r}/{ch}"] = round(diagnose(os.path.join(a.runs, r), a.data_dir,
                                                  CHANGES[ch][1], path, a.episodes, a.draws))
        diags[r, ch] = json.load(open(path))
    anchors = {k: d["demo_scenes_anchors"] for k, d in diags.items() if "demo_scenes_anchors" in d}
    per_measure = {m: cells(diags, groups, changes, m) for m in MEASURES}
    per_measure = {m: cs for m, cs in per_measure.items() if any(cs.values())}
    hits = task_hits(anchors, groups, changes)
    if any(hits.values()):
        per_measure[TASK_HITS] = hits
    closest = {f"{r}/{ch}": d["demo_scenes_closed_loop"].get("closest_to_grasp_point_m")
               for (r, ch), d in diags.items()}
    if ref:
        per_measure = with_reference(ref["cells"], per_measure)
        groups = {**ref["runs"], **groups}
        closest = {**ref.get("closest_to_grasp_point_m", {}), **closest}
    payload = dict(
        provenance(), what="CPU seed runs in their training scenes, changed around the target",
        reference=ref and dict(file=os.path.basename(a.reference), commit=ref.get("commit")),
        runs=groups, changes={c: CHANGES[c][1] for c in changes},
        training={r: training_summary(os.path.join(a.runs, r)) for r in dict.fromkeys(
            r for r, _ in diags)},
        episodes_per_run=a.episodes * a.draws, seconds_this_call=seconds,
        diagnosed_at={f"{r}/{ch}": d.get("commit") for (r, ch), d in diags.items()},
        scene_change={f"{r}/{ch}": d.get("demo_scene_change") for (r, ch), d in diags.items()},
        cells=per_measure, closest_to_grasp_point_m=closest,
        first_frame_anchors={f"{r}/{ch}": v for (r, ch), v in anchors.items()})
    of = {m: "of the episodes" for m in MEASURES}
    of[ON_TARGET] = of[ON_DISTRACTOR] = "of the episodes that closed"
    of[TASK_HITS] = "of the first frames x cameras with the grasp point in view"
    md = "\n\n".join(tables.success_table(
        dict(policies=cs), columns=changes, average=False, rate=m[0].upper() + m[1:],
        title=f"{m} ({of[m]}), pooled over seeds; * against {next(iter(groups))}")
        for m, cs in per_measure.items()) + "\n"
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    jp, mp = tables.write_outputs(os.path.dirname(os.path.abspath(a.out)),
                                  os.path.basename(a.out), payload, md)
    plot(per_measure, changes, a.out + ".png", [f"seed {s}" for s in seeds])
    print(md)
    print(f"wrote {jp}, {mp}, {a.out}.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
