"""posa_jax.config: a saved config merged over today's defaults once, the generate section."""

import os

import pytest

from posa_jax.config import base_config, eval_defaults, generate_defaults, with_defaults


def test_a_saved_config_gets_the_keys_added_since():
    saved = base_config().to_dict()
    del saved["model"]["grasp_frame"], saved["loss"]["keypoint_weight"]
    saved["model"]["refine"] = "none"
    saved["model"]["retired_key"] = 3          # a key the schema no longer has: kept
    saved["eval"] = {"trials": 7}
    cfg = with_defaults(saved, {"eval": eval_defaults(), "generate": generate_defaults()})
    assert cfg.model.grasp_frame == base_config().model.grasp_frame
    assert cfg.loss.keypoint_weight == base_config().loss.keypoint_weight
    assert cfg.model.refine == "none" and cfg.model.retired_key == 3
    assert cfg.eval.trials == 7 and cfg.eval.replan_every == eval_defaults().replan_every
    assert "generate" not in cfg               # only the sections the saved config has


def test_generate_writes_where_the_trainer_reads():
    c = base_config()
    c.generate = generate_defaults(c.data)
    c.data.dir, c.data.name = "runs/x/data", "demos"
    assert (c.generate.data_dir, c.generate.name) == ("runs/x/data", "demos")
    assert generate_defaults().data_dir == ""  # no data section: nothing is written


def test_a_stray_positional_argument_is_refused():
    """The tools take flags only: ``--checkpoint a b`` is an error naming ``b`` (it judged
    ``a`` alone before), not a silent drop."""
    import subprocess
    import sys

    from absl import app
    from posa_jax.cli import refuse_positional
    refuse_positional(["prog"])
    with pytest.raises(app.UsageError, match="unexpected argument 'b': .*flags only"):
        refuse_positional(["prog", "b"])
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.run([sys.executable, "-m", "posa_jax.evaluate", "--config",
                           "configs/tiny.py", "--checkpoint", "expert", "random"],
                          cwd=root, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1
    assert "unexpected argument 'random'" in proc.stderr
    assert "--checkpoint A --checkpoint B" in proc.stderr
