"""The diagnostic ladder of a grasp config: each rung one command, all results in one JSON.

    python -m experiments.grasp_ladder --config configs/cpu_grasp.py --runs runs/ladder \
        --out experiments/results/grasp_ladder_cpu.json

Rungs (each is a plain CLI call; a finished one is skipped when the command is run again):
  0. demos -> RLDS (``posa_jax.data.generate``) unless the config's dataset exists;
  1. oracle: the same policy and recipe with the target's true grasp pose as a privileged
     token (``--config.model.oracle=True``), judged closed loop on held-out seeds. It must
     solve the task: then the flow transformer, the actions, the control and the evaluation
     work apart from perception;
  2. the policy itself, trained and judged the same way (closed-loop success, basic);
  3. the same policy with every camera image blanked (``config.eval.blank_images``): it must
     fail without its cameras;
  4. ``scene_use`` of its first chunk on the validation split (``posa_jax.diagnose``): 1 reads
     the scene as well as the expert, 0 is blind.
``--variant NAME=FLAGS`` (repeatable) trains and judges further variants (rung 2 only), e.g.
``--variant uniform=--config.model.refine=none``. Writes the JSON with each rung's command,
seconds and result, and the thresholds the issue asks for.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def sh(cmd: list[str], log: str) -> float:
    """Runs ``cmd`` from the repository root with its output in ``log``; seconds taken."""
    t0 = time.time()
    print("[ladder] " + " ".join(shlex.quote(c) for c in cmd), flush=True)
    with open(log, "w") as f:
        rc = subprocess.call(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT)
    if rc:
        raise SystemExit(f"[ladder] command failed (rc {rc}); see {log}")
    return time.time() - t0


def trained(workdir: str) -> bool:
    return os.path.isfile(os.path.join(workdir, "export", "config.json"))


def train(config: str, workdir: str, flags: list[str], logs: str, name: str) -> dict:
    cmd = [sys.executable, "-m", "posa_jax.train", "--config", config, "--workdir", workdir,
           *flags]
    secs = None if trained(workdir) else sh(cmd, os.path.join(logs, f"train_{name}.log"))
    hist = json.load(open(os.path.join(workdir, "train_history.json")))
    vals = [h["val_loss"] for h in hist if "val_loss" in h]
    return dict(command=" ".join(cmd), seconds=secs, val_loss=vals[-1] if vals else None,
                steps=max(h["step"] for h in hist))


def judge(config: str, workdir: str, trials: int, flags: list[str], logs: str,
          name: str) -> dict:
    out = os.path.join(workdir, f"eval_{name}")
    cmd = [sys.executable, "-m", "posa_jax.evaluate", "--config", config, "--checkpoint",
           workdir, "--conditions", "basic", "--trials", str(trials), "--output", out, *flags]
    res_path = os.path.join(out, "results.json")
    secs = None if os.path.isfile(res_path) else sh(cmd, os.path.join(logs, f"eval_{name}.log"))
    cells = json.load(open(res_path))["policies"]
    cell = next(iter(cells.values()))["basic"]
    return dict(command=" ".join(cmd), seconds=secs, trials=cell["trials"],
                successes=cell["successes"], success_rate=cell["success_rate"],
                ci95=cell["ci95"], reversals=cell["reversals"])


def scene_use(workdir: str, data_dir: str, logs: str) -> dict:
    out = os.path.join(workdir, "diagnose_val.json")
    cmd = [sys.executable, "-m", "posa_jax.diagnose", "--checkpoint", workdir,
           "--data-dir", data_dir, "--split", "val", "--episodes", "12", "--scenes",
           "0", "--expert-draws", "2", "--out", out]
    secs = None if os.path.isfile(out) else sh(cmd, os.path.join(logs, "diagnose_val.log"))
    d = json.load(open(out))
    return dict(command=" ".join(cmd), seconds=secs, scene_use=d["start_chunk"].get("scene_use"),
                start_chunk=d["start_chunk"], anchors=d.get("anchors"))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/cpu_grasp.py")
    ap.add_argument("--runs", default="runs/ladder")
    ap.add_argument("--trials", type=int, default=24, help="basic trials per object")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--skip-oracle", action="store_true")
    ap.add_argument("--variant", action="append", default=[],
                    help="NAME=FLAGS: another variant to train and judge (rung 2)")
    ap.add_argument("--flags", default="",
                    help="extra --config.* flags for every training (e.g. a shorter schedule)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    from posa_jax.config import load_config_file
    from posa_jax.data import rlds
    from posa_jax.provenance import provenance
    cfg = load_config_file(os.path.join(ROOT, a.config))
    logs = os.path.join(ROOT, a.runs, "logs")
    os.makedirs(logs, exist_ok=True)
    out = dict(provenance(), config=a.config, seed=a.seed, trials_per_object=a.trials,
               thresholds=dict(oracle_success=0.5, policy_success=0.5, blank_success_max=0.1,
                               scene_use=0.5), rungs={})
    t0 = time.time()
    data_dir = str(cfg.data.dir)
    if not any(d.split("/")[0] == cfg.data.name for d in rlds.available_datasets(data_dir)):
        out["rungs"]["data"] = dict(seconds=sh(
            [sys.executable, "-m", "posa_jax.data.generate", "--config", a.config],
            os.path.join(logs, "generate.log")))
    seed = [f"--config.seed={a.seed}"] + a.flags.split()
    path = a.out or os.path.join(ROOT, a.runs, "ladder.json")

    def save():
        out["seconds"] = time.time() - t0
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        with open(path, "w") as f:
            json.dump(out, f, indent=1)

    if not a.skip_oracle:
        wd = os.path.join(a.runs, f"oracle_s{a.seed}")
        out["rungs"]["oracle"] = dict(train=train(a.config, wd, seed + [
            "--config.model.oracle=True"], logs, "oracle"),
            basic=judge(a.config, wd, a.trials, [], logs, "basic"))
        save()
    wd = os.path.join(a.runs, f"policy_s{a.seed}")
    out["rungs"]["policy"] = dict(train=train(a.config, wd, seed, logs, "policy"),
                                  basic=judge(a.config, wd, a.trials, [], logs, "basic"))
    save()
    out["rungs"]["blank_images"] = judge(a.config, wd, a.trials,
                                         ["--config.eval.blank_images=True"], logs, "blank")
    save()
    out["rungs"]["scene_use_val"] = scene_use(wd, data_dir, logs)
    save()
    for spec in a.variant:
        name, _, flags = spec.partition("=")
        vwd = os.path.join(a.runs, f"{name}_s{a.seed}")
        out["rungs"][name] = dict(flags=flags, train=train(a.config, vwd, seed + flags.split(),
                                                           logs, name),
                                  basic=judge(a.config, vwd, a.trials, [], logs, "basic"))
        save()
    r = out["rungs"]
    out["passed"] = dict(
        oracle=None if "oracle" not in r else r["oracle"]["basic"]["success_rate"] >= 0.5,
        policy=r["policy"]["basic"]["success_rate"] >= 0.5,
        blank_fails=r["blank_images"]["success_rate"] <= 0.1,
        scene_use=(r["scene_use_val"]["scene_use"] or 0) > 0.5)
    save()
    print(json.dumps(out["passed"]))
    print(f"[ladder] wrote {path}")


if __name__ == "__main__":
    main()
