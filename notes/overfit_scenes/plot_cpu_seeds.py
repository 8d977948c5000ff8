"""The CPU seed comparison as a picture: per-seed success and lifted-after-the-grasp rates of
each variant with their 95% intervals, against the rates pooled over the variant's seeds.

    python -m notes.overfit_scenes.plot_cpu_seeds [--results notes/overfit_scenes/posa_vs_uniform_cpu.json]

Reads the results file's ``runs`` (``<variant>``, ``<variant>_s1``, ... are one variant's
training seeds) and writes ``<results stem>_seeds.png`` beside it (``--out`` elsewhere).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys

HERE = os.path.dirname(os.path.abspath(__file__))

from posa_jax import tables  # noqa: E402
from posa_jax import viz  # noqa: E402

DEFAULT = os.path.join(HERE, "posa_vs_uniform_cpu.json")
MEASURES = {"success": ("successes", "episodes"), "lifted after the grasp":
            ("lifted_after_grasp", "grasped")}


RUN = re.compile(r"(.+?)(?:_s(\d+))?")


def seed_of(run: str) -> int:
    """``<variant>`` is seed 0, ``<variant>_s<k>`` seed k."""
    return int(RUN.fullmatch(run).group(2) or 0)


def seed_groups(runs: dict) -> dict:
    """{variant: [run, ...]}: runs named ``<variant>`` or ``<variant>_s<k>``, seed order."""
    groups: dict = {}
    for run in runs:
        groups.setdefault(RUN.fullmatch(run).group(1), []).append((seed_of(run), run))
    return {v: [r for _, r in sorted(rs)] for v, rs in groups.items()}


def measure_cells(runs: dict, groups: dict, num: str, den: str) -> dict:
    """{variant: pooled cell with per-seed cells} of one closed-loop proportion."""
    out = {}
    for v, names in groups.items():
        cl = [runs[r]["closed_loop"] for r in names]
        seeds = [dict(tables.pooled([dict(successes=c[num], trials=c[den])]), run=r)
                 for c, r in zip(cl, names)]
        out[v] = dict(tables.pooled(seeds), seeds=seeds)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", default=DEFAULT)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    res = json.load(open(args.results))
    if "runs" not in res:
        raise SystemExit(f"{args.results} has no 'runs' section (a CPU seed comparison file)")
    groups = seed_groups(res["runs"])
    most = max(groups.values(), key=len)
    names = [f"seed {seed_of(r)}" for r in most]
    plt = viz._agg()
    width = len(MEASURES) * (1 + 1.1 * len(groups))
    fig, axes = plt.subplots(1, len(MEASURES), figsize=(width, 3.4))
    for ax, (label, (num, den)) in zip(axes, MEASURES.items()):
        viz.seed_spread(measure_cells(res["runs"], groups, num, den), None, ax=ax,
                        title=f"{label} (of {den})", ylabel="rate", seed_names=names)
    fig.suptitle(f"{res.get('device', '')}: per seed (dots, 95% CI) and pooled over seeds "
                 f"(grey band)", fontsize=9)
    fig.tight_layout()
    out = args.out or os.path.splitext(args.results)[0] + "_seeds.png"
    fig.savefig(out, dpi=130)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
