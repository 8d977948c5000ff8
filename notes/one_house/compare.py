"""Did a refactor change behaviour? Two quickstart runs (before, after) compared field by field.

    python -m notes.one_house.compare BEFORE_WORKDIR AFTER_WORKDIR [--out F.json] [--labels A,B]

Each workdir is one ``python -m posa_jax.quickstart`` run. Compared: the demos (how many were
kept, the dataset's statistics), the training losses at every logged step, and every
evaluation cell without its timings (successes, per object, steps to success, path length,
reversals, the distance curve). Wall times are reported, not compared. Exit status 0 when all
of it is identical.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

TIMING = ("seconds", "inference_ms_per_action", "inference_ms_per_call")
LOGGED = ("samples_per_s", "steps_per_s", "data_wait_frac")


def load(workdir: str) -> dict:
    run = os.path.join(workdir, "posa")
    with open(os.path.join(workdir, "quickstart_summary.json")) as f:
        summary = json.load(f)
    with open(os.path.join(run, "train_history.json")) as f:
        history = [{k: v for k, v in row.items() if k not in LOGGED} for row in json.load(f)]
    with open(os.path.join(run, "norm_stats.json")) as f:
        stats = json.load(f)
    with open(os.path.join(workdir, "eval", "results.json")) as f:
        cells = {label: {cond: {k: v for k, v in cell.items() if k not in TIMING}
                         for cond, cell in conds.items()}
                 for label, conds in json.load(f)["policies"].items()}
    kept = summary.get("generate", {}).get("successes")
    return dict(kept=kept, stats=stats, history=history, cells=cells,
                seconds={k: v for k, v in summary.items() if k.endswith("seconds")})


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before")
    ap.add_argument("after")
    ap.add_argument("--out", default=None)
    ap.add_argument("--labels", default=None, help="BEFORE,AFTER names for the JSON (default: "
                    "the paths), e.g. the commits")
    a = ap.parse_args(argv)
    b, c = load(a.before), load(a.after)
    same = {k: b[k] == c[k] for k in ("kept", "stats", "history", "cells")}
    labels = a.labels.split(",") if a.labels else [a.before, a.after]
    out = dict(before=labels[0], after=labels[1], identical=same, all_identical=all(same.values()),
               logged_rows=len(c["history"]),
               last_train_loss=[[r["loss"] for r in h["history"] if "loss" in r][-1]
                                for h in (b, c)],
               last_val_loss=[[r["val_loss"] for r in h["history"] if "val_loss" in r][-1]
                              for h in (b, c)],
               success={lab: {cond: [b["cells"][lab][cond]["successes"], cell["successes"],
                                     cell["trials"]] for cond, cell in conds.items()}
                        for lab, conds in c["cells"].items()},
               seconds=dict(before=b["seconds"], after=c["seconds"]))
    text = json.dumps(out, indent=1)
    print(text)
    if a.out:
        with open(a.out, "w") as f:
            f.write(text + "\n")
    return 0 if out["all_identical"] else 1


if __name__ == "__main__":
    sys.exit(main())
