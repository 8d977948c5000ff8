"""The first rung of the diagnostic ladder as a test: ``configs/oracle.py`` through
``posa_jax.quickstart`` for real (demos from the MJX expert, RLDS, training, a closed-loop
evaluation on held-out seeds), and the oracle must grasp in at least half of its trials. So
the flow transformer, the end-effector actions, the IK execution and the evaluation work apart
from perception.

It takes about 6 minutes on 2 cores, more than the suite's 20-minute budget leaves, so it runs
on request:

    POSA_SLOW_TESTS=1 bash scripts/test.sh tests/test_oracle.py
"""

import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.skipif(os.environ.get("POSA_SLOW_TESTS") != "1",
                    reason="about 6 min on 2 cores; POSA_SLOW_TESTS=1 runs it")
def test_the_oracle_grasps(tmp_path):
    """The quickstart command itself, compiled at XLA's default level: at the suite's -O0 its
    training and rollouts ran more than twice as long."""
    from tests.synthetic import xla_default_level
    run = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "posa_jax.quickstart", "--config",
                           "configs/oracle.py", "--workdir", str(run),
                           f"--config.data.dir={tmp_path / 'data'}"],
                          cwd=ROOT, env=xla_default_level(), capture_output=True, text=True,
                          timeout=1800)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads((run / "quickstart_summary.json").read_text())
    assert out["generate"]["successes"] >= 40          # of 50 expert demos
    res = json.loads(open(os.path.join(out["eval_dir"], "results.json")).read())
    cell = res["policies"]["posa"]["basic"]
    assert cell["trials"] == 12 and set(cell["per_object"]) == {"bread", "carrot"}
    assert cell["success_rate"] >= 0.5, cell["per_object"]
