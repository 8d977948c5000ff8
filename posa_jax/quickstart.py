"""The whole chain in one command: demos -> RLDS -> training -> checkpoint -> evaluation.

    python -m posa_jax.quickstart --config configs/quickstart.py --workdir runs/quickstart

An existing dataset in ``config.data.dir`` is reused; an existing workdir is resumed.
"""

from __future__ import annotations

import json
import os
import time


def run(config, workdir: str) -> dict:
    from posa_jax.data import generate as gen, rlds
    from posa_jax.evaluate import evaluate, parse_conditions
    from posa_jax.train import train

    t_all = time.time()
    out = dict(workdir=os.path.abspath(workdir))
    data_dir, name = str(config.data.dir), str(config.data.name)
    t0 = time.time()
    if any(d.split("/")[0] == name for d in rlds.available_datasets(data_dir)):  # name/version
        out["dataset"] = rlds.dataset_path(data_dir, name)
        print(f"[quickstart] reusing dataset {out['dataset']}")
    else:
        episodes, summary = gen.generate(config)
        print(f"[quickstart] demos: {summary['successes']}/{summary['attempted']} kept "
              f"({100 * summary['success_rate']:.0f}%), {summary['seconds']:.0f} s")
        out["dataset"] = gen.save_episodes(episodes, data_dir, name)
        out["generate"] = summary
    out["generate_seconds"] = time.time() - t0

    t0 = time.time()
    run_dir = os.path.join(workdir, "posa")
    out["train"] = train(config, run_dir)
    out["train_seconds"] = time.time() - t0

    t0 = time.time()
    eval_dir = config.eval.output or os.path.join(workdir, "eval")
    judged = [run_dir] + (["expert"] if config.eval.expert else [])
    res = evaluate(config, judged, parse_conditions(config.eval.conditions),
                   int(config.eval.trials), eval_dir, int(config.eval.videos))
    out["eval"] = {p: {c: round(v["success_rate"], 3) for c, v in cells.items()}
                   for p, cells in res["policies"].items()}
    out["eval_dir"] = os.path.abspath(eval_dir)
    out["eval_seconds"] = time.time() - t0
    out["total_seconds"] = time.time() - t_all
    with open(os.path.join(workdir, "quickstart_summary.json"), "w") as f:
        json.dump(out, f, indent=2, default=str)
    return out


def main(argv=None):
    from absl import app, flags
    from ml_collections import config_flags

    config_flags.DEFINE_config_file("config", "configs/quickstart.py", "config file")
    flags.DEFINE_string("workdir", "runs/quickstart", "where everything goes")

    def _main(rest):
        from posa_jax.cli import refuse_positional
        refuse_positional(rest)
        from absl import logging
        logging.set_verbosity(logging.WARNING)  # orbax logs every save at INFO
        from posa_jax import compile_cache
        compile_cache.enable()
        out = run(flags.FLAGS.config, flags.FLAGS.workdir)
        print("\n[quickstart] done in {:.0f} s".format(out["total_seconds"]))
        print(f"  dataset      {out['dataset']}")
        print(f"  checkpoints  {out['train']['workdir']}/checkpoints (export: "
              f"{out['train']['export']})")
        print(f"  tensorboard  {out['train']['workdir']}/tb")
        print(f"  evaluation   {out['eval_dir']} (results.md, results.json, "
              f"distance_curves.png, videos/)")
        print(f"  success      {json.dumps(out['eval'])}")

    app.run(_main, argv=argv)


if __name__ == "__main__":
    main()
