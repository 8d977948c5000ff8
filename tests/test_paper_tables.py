"""experiments/paper_tables.py's train-then-evaluate loop for real at the smallest size, on the
tiny checkpoint's config (the ``tiny_checkpoint`` fixture compiles the training program it
reuses)."""

import json


def test_seeded_variants_train_evaluate_and_resume(tiny_checkpoint, tmp_path, capsys):
    """paper_tables' train-then-evaluate loop for real at the smallest size: one variant x two
    training seeds on 4 synthetic episodes (2 steps each, the tiny checkpoint's config, so its
    compiled training program is reused), each judged in one basic episode.
    Each seed trains in its own workdir from its own initial params, the table pools them, and
    the same call again redoes nothing (no time left, yet it returns the same cells)."""
    import argparse
    from experiments import paper_tables
    from posa_jax import runs
    from posa_jax.config import eval_defaults
    from tests.synthetic import tiny_run_config
    cfg = tiny_run_config(str(tmp_path / "data"))
    cfg.eval = eval_defaults()
    cfg.eval.trials, cfg.eval.objects, cfg.eval.videos, cfg.eval.max_batch = 1, ("bread",), 0, 0
    cfg.sim.episode_length = 20
    args = argparse.Namespace(seeds=[0, 1], runs=str(tmp_path / "runs"), conditions=["basic"],
                              eval_reserve=0.0, eval_group=0)
    res, md = paper_tables._success("T", {"full": {}}, cfg, args, runs.Budget(0))
    groups = res["groups"]
    assert groups == {"full": ["full", "full_s1"]}
    markers = {r: runs.read_marker(str(tmp_path / "runs" / r)) for r in groups["full"]}
    assert markers["full_s1"]["overrides"] == {"seed": 1} and markers["full"]["overrides"] == {}
    assert all(m["finished"] for m in markers.values())
    seed_rows = md.split("### T: each training seed")[1].splitlines()
    assert any(r.startswith("| full, seed 1 | ") and r.endswith("(n=1) |") for r in seed_rows)
    saved = [json.load(open(tmp_path / "runs" / r / "config.json")) for r in groups["full"]]
    assert [c["seed"] for c in saved] == [0, 1]
    first = [json.load(open(tmp_path / "runs" / r / "train_history.json"))[0]["loss"]
             for r in groups["full"]]
    assert first[0] != first[1]          # different initial params and batches
    pooled_cell = res["policies"]["full"]["basic"]
    assert pooled_cell["trials"] == 2 and len(pooled_cell["seeds"]) == 2
    assert [res["runs"][r]["basic"]["trials"] for r in groups["full"]] == [1, 1]
    capsys.readouterr()
    again = paper_tables._run(cfg, {"full": {}}, args, runs.Budget(1e-9))
    assert again[0]["policies"] == res["policies"]
    assert "[train]" not in capsys.readouterr().out
