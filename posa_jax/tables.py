"""Significance marks and the paper-table writers (pure functions over results dicts; no JAX).

A results dict has the shape ``posa_jax.evaluate.evaluate`` returns::

    {"meta": {"conditions": [...], ...},
     "policies": {label: {condition: cell}}}

where a cell holds at least ``trials``, ``successes``, ``success_rate`` and ``ci95``
(a 95% Wilson interval). Tables show every success cell as ``rate [lo, hi] (n)``.

Significance rule: two success rates differ significantly only when their 95% intervals do not
overlap (a conservative test: non-overlapping 95% intervals imply p < 0.05, overlapping ones do
not imply the opposite). A cell that differs from the reference row (the first policy, PosA)
that way is marked ``*``; everything else is reported as not distinguishable at this sample size.

Training seeds: a policy variant trained with several seeds (``pool_seeds``) has cells that pool
the episodes of its seeds and keep each seed's own count under ``seeds``. The episode interval
of a pooled cell says nothing about the spread between trainings, which can be larger, so two
such cells count as different only when, besides their intervals, the ranges of their per-seed
rates do not overlap either (every seed of one variant above every seed of the other).
"""

from __future__ import annotations

import json
import os

from posa_jax.stats import wilson

SIG_MARK = "*"


def intervals_overlap(a, b) -> bool:
    """True when the closed intervals a = [lo, hi] and b = [lo, hi] share at least one point."""
    (alo, ahi), (blo, bhi) = a, b
    if alo > ahi or blo > bhi:
        raise ValueError(f"malformed interval(s) {a}, {b}: lo must not exceed hi")
    return alo <= bhi and blo <= ahi


def significant(a, b) -> bool:
    """The difference between two 95% intervals counts only when they do not overlap."""
    return not intervals_overlap(a, b)


def pooled(cells) -> dict:
    """Success over several cells (e.g. the conditions of one policy) as one proportion:
    dict(trials, successes, success_rate, ci95) with the Wilson interval of the pooled count.
    When every cell has the same per-seed runs (``seeds``), each seed is pooled too."""
    n = sum(int(c["trials"]) for c in cells)
    k = sum(int(c["successes"]) for c in cells)
    out = dict(trials=n, successes=k, success_rate=k / n if n else 0.0, ci95=list(wilson(k, n)))
    runs = [[s["run"] for s in c.get("seeds", [])] for c in cells]
    if cells and runs[0] and all(r == runs[0] for r in runs):
        out["seeds"] = [dict(pooled([c["seeds"][i] for c in cells]), run=run)
                        for i, run in enumerate(runs[0])]
    return out


def pool_seeds(results: dict, groups: dict) -> dict:
    """Results over training runs -> results over variants: ``groups[variant]`` names its runs
    (one per seed); each of the variant's cells pools its runs' episodes (``pooled``) and keeps
    the runs' own cells, trimmed to counts, under ``seeds``. A condition missing from any run is
    left out."""
    pols = results["policies"]
    out = {}
    for variant, names in groups.items():
        conds = [c for c in pols[names[0]] if all(c in pols[n] for n in names)]
        out[variant] = {}
        for c in conds:
            seeds = [dict(pooled([pols[n][c]]), run=n) for n in names]
            out[variant][c] = dict(pooled(seeds), seeds=seeds)
    return dict(results, policies=out)


def seed_range(cell):
    """(lowest, highest) per-seed success rate of a pooled cell, None with fewer than 2 seeds."""
    rates = [s["success_rate"] for s in cell.get("seeds", [])]
    return (min(rates), max(rates)) if len(rates) > 1 else None


def fmt_cell(cell, mark: str = "") -> str:
    """'74.9 [68, 81] (n=200)*' : success %, 95% interval in %, trial count, significance;
    a cell pooled over seeds adds its per-seed range: '(n=600; seeds 70-80)'."""
    lo, hi = cell["ci95"]
    sr = seed_range(cell)
    seeds = f"; seeds {100 * sr[0]:.0f}-{100 * sr[1]:.0f}" if sr else ""
    return (f"{100 * cell['success_rate']:.1f} [{100 * lo:.0f}, {100 * hi:.0f}] "
            f"(n={cell['trials']}{seeds}){mark}")


def _fmt(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def mark_vs(cell, ref) -> str:
    """SIG_MARK when ``cell`` and the reference cell are significantly different: disjoint
    intervals and, when both were pooled over several seeds, disjoint per-seed ranges."""
    if ref is None or cell is ref:
        return ""
    ranges = seed_range(cell), seed_range(ref)
    if None not in ranges and intervals_overlap(*ranges):
        return ""
    return SIG_MARK if significant(cell["ci95"], ref["ci95"]) else ""


def success_table(results: dict, columns=None, title: str = "", average: bool = True,
                  labels: dict | None = None, marks: bool = True, rate: str = "Success") -> str:
    """Markdown: rows policies, columns conditions (+ pooled average); the first row is the
    reference for the significance marks (none with ``marks=False``); ``rate`` names what the
    cells count (their ``successes`` of ``trials``)."""
    conds = list(columns or results["meta"]["conditions"])
    pols = results["policies"]
    labels = labels or {}
    names = list(pols)
    ref = pols[names[0]] if names and marks else {}
    head = ["Policy"] + [c.replace("_", " ") for c in conds] + (["Average"] if average else [])
    lines = ([f"### {title}", ""] if title else []) + [
        "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name in names:
        cells = pols[name]
        row = [labels.get(name, name)]
        for c in conds:
            row.append(fmt_cell(cells[c], mark_vs(cells[c], ref.get(c))) if c in cells else "-")
        if average:
            have = [cells[c] for c in conds if c in cells]
            ref_have = [ref[c] for c in conds if c in ref]
            avg = pooled(have) if have else None
            ref_avg = pooled(ref_have) if ref_have and name != names[0] else None
            row.append(fmt_cell(avg, mark_vs(avg, ref_avg)) if avg else "-")
        lines.append("| " + " | ".join(row) + " |")
    pooled_note = "Average pools the trials of the columns. " if average else ""
    seeded = any("seeds" in c for cells in pols.values() for c in cells.values())
    seed_note = ("Cells pool the episodes of the variant's training seeds; 'seeds lo-hi' is the "
                 "range of the per-seed rates, and a difference is marked only when the seed "
                 "ranges do not overlap either. " if seeded else "")
    mark_note = (f"{SIG_MARK} = the interval does not overlap the first row's (significant); "
                 f"unmarked differences are not distinguishable at this sample size." if marks
                 else "No significance marks in this table.")
    lines += ["", f"{rate} in % with the 95% Wilson interval and the trial count per cell; "
              f"{pooled_note}{seed_note}{mark_note}"]
    return "\n".join(lines) + "\n"


def efficiency_rows(results: dict, train: dict, condition: str = "basic",
                    control_dt: float = 0.05, replan_every: int = 10) -> dict:
    """Table 3 numbers per policy.

    ``train[label]``: dict(seconds, steps, steps_per_s or None) from the training calls.
    Total time per task = steps x control_dt (the arm executing at the control rate) + calls x
    ms per call (calls = ceil(steps / replan_every)): simulated wall time with inference.
    """
    out = {}
    for name, cells in results["policies"].items():
        cell = cells.get(condition, {})
        steps = cell.get("steps_to_success")
        ms_call = cell.get("inference_ms_per_call")
        ms_act = cell.get("inference_ms_per_action")
        total = None
        if steps is not None:
            calls = -(-steps // replan_every)
            total = steps * control_dt + calls * (ms_call or 0.0) / 1e3
        tr = train.get(name, {})
        out[name] = dict(train_seconds=tr.get("seconds"), train_steps=tr.get("steps"),
                         train_steps_per_s=tr.get("steps_per_s"), ms_per_call=ms_call,
                         ms_per_action=ms_act, steps_per_success=steps, total_s=total,
                         success=cell.get("success_rate"), trials=cell.get("trials"),
                         successes_counted=cell.get("successes"))
    return out


def efficiency_table(rows: dict, title: str = "", condition: str = "basic") -> str:
    head = ["Policy", "Train time (s)", "Train steps", "Steps/s", "ms / call", "ms / action",
            "Action steps / success", "Total per task (s)", "Successes"]
    lines = ([f"### {title}", ""] if title else []) + [
        "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, r in rows.items():
        lines.append("| " + " | ".join([
            name, _fmt(r["train_seconds"], ".0f"), _fmt(r["train_steps"], "d"),
            _fmt(r["train_steps_per_s"], ".1f"), _fmt(r["ms_per_call"], ".2f"),
            _fmt(r["ms_per_action"], ".3f"), _fmt(r["steps_per_success"], ".1f"),
            _fmt(r["total_s"], ".2f"),
            f"{_fmt(r['successes_counted'], 'd')}/{_fmt(r['trials'], 'd')}"]) + " |")
    lines += ["", f"Train time: wall seconds summed over the training calls (compile and "
              f"checkpoints included); Steps/s: the last logged rate (mean since that call "
              f"started, compile included). Inference: one policy call "
              f"at batch 1 (a chunk; ms / action = per call / replan_every). Steps and total "
              f"time are means over the successful episodes of `{condition}` (total = steps x "
              f"control period + calls x ms per call)."]
    return "\n".join(lines) + "\n"


def write_outputs(out_dir: str, name: str, payload: dict, markdown: str) -> tuple[str, str]:
    """``<out_dir>/<name>.json`` and ``<name>.md``; returns both paths."""
    os.makedirs(out_dir, exist_ok=True)
    jp, mp = os.path.join(out_dir, f"{name}.json"), os.path.join(out_dir, f"{name}.md")
    with open(jp, "w") as f:
        json.dump(payload, f, indent=1, default=str)
    with open(mp, "w") as f:
        f.write(markdown)
    return jp, mp
