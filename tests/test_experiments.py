"""The experiment scripts' pure parts: the significance rule on closed-form cases, the table
writers on a hand-made results dict, the data-subset order and the resumable bookkeeping (no
training, no evaluation)."""

import json
import math

import pytest

from posa_jax import runs, tables
from posa_jax.stats import wilson


def cell(k, n, steps=None, ms=None):
    return dict(trials=n, successes=k, success_rate=k / n, ci95=list(wilson(k, n)),
                steps_to_success=steps, inference_ms_per_call=ms,
                inference_ms_per_action=None if ms is None else ms / 10)


def test_intervals_overlap_closed_form():
    assert tables.intervals_overlap([0.1, 0.3], [0.2, 0.5])
    assert tables.intervals_overlap([0.1, 0.3], [0.3, 0.5])      # touching counts as overlap
    assert not tables.intervals_overlap([0.1, 0.3], [0.31, 0.5])
    assert tables.intervals_overlap([0.0, 1.0], [0.4, 0.45])     # containment
    assert tables.significant([0.6, 0.8], [0.1, 0.3])
    assert not tables.significant([0.2, 0.4], [0.35, 0.6])
    with pytest.raises(ValueError, match="malformed"):
        tables.intervals_overlap([0.5, 0.2], [0.1, 0.3])


def test_significance_with_wilson_intervals():
    # 90/100 vs 50/100: Wilson intervals [0.83, 0.94] and [0.40, 0.60] do not overlap
    assert tables.significant(wilson(90, 100), wilson(50, 100))
    # 6/10 vs 4/10: far too few trials to tell apart
    assert not tables.significant(wilson(6, 10), wilson(4, 10))
    # the same rates with 1000 trials each are distinguishable
    assert tables.significant(wilson(600, 1000), wilson(400, 1000))


def test_pooled_average():
    p = tables.pooled([cell(3, 10), cell(7, 10)])
    assert (p["trials"], p["successes"], p["success_rate"]) == (20, 10, 0.5)
    assert p["ci95"] == pytest.approx(list(wilson(10, 20)))


def results():
    return dict(meta=dict(conditions=["basic", "unseen_lighting"]), policies={
        "posa": {"basic": cell(90, 100, 52.0, 4.0), "unseen_lighting": cell(60, 100, 60.0, 4.0)},
        "uniform": {"basic": cell(50, 100, 70.5, 3.0), "unseen_lighting": cell(55, 100)}})


def test_success_table_marks_and_counts():
    md = tables.success_table(results(), title="T1", labels={"posa": "PosA"})
    lines = md.splitlines()
    assert lines[0] == "### T1"
    assert lines[2] == "| Policy | basic | unseen lighting | Average |"
    posa, uni = lines[4], lines[5]
    assert posa.startswith("| PosA | 90.0 [83, 94] (n=100) |") and "*" not in posa
    # basic differs (no overlap), lighting does not; the pooled averages 75% vs 52.5% of 200 do
    assert "| 50.0 [40, 60] (n=100)* |" in uni
    assert "55.0 [45, 64] (n=100) |" in uni
    assert uni.endswith("52.5 [46, 59] (n=200)* |")
    assert "95% Wilson interval" in md


def test_success_table_missing_cells_and_no_average():
    res = results()
    del res["policies"]["uniform"]["unseen_lighting"]
    md = tables.success_table(res, average=False)
    assert "| uniform | 50.0 [40, 60] (n=100)* | - |" in md
    assert "Average" not in md.splitlines()[0]


def test_efficiency_rows_and_table():
    train = {"posa": dict(seconds=3600.0, steps=20000, steps_per_s=6.0)}
    rows = tables.efficiency_rows(results(), train, "basic", control_dt=0.05, replan_every=10)
    r = rows["posa"]
    # 52 steps -> 6 policy calls of 4 ms: 52 * 0.05 + 6 * 0.004 s
    assert r["total_s"] == pytest.approx(2.6 + 0.024)
    assert (r["ms_per_call"], r["ms_per_action"], r["train_seconds"]) == (4.0, 0.4, 3600.0)
    assert rows["uniform"]["train_seconds"] is None
    assert rows["uniform"]["total_s"] == pytest.approx(70.5 * 0.05 + 8 * 0.003)
    md = tables.efficiency_table(rows, title="T3")
    assert "| posa | 3600 | 20000 | 6.0 | 4.00 | 0.400 | 52.0 | 2.62 | 90/100 |" in md
    assert "| uniform | - | - | - |" in md


def test_write_outputs(tmp_path):
    jp, mp = tables.write_outputs(str(tmp_path / "t1"), "table1", results(), "| x |\n")
    assert json.load(open(jp))["policies"]["posa"]["basic"]["trials"] == 100
    assert open(mp).read() == "| x |\n"


def test_balanced_order_spreads_over_cells():
    meta = [dict(object=o, grid_cell=c, seed=s) for s, (o, c) in enumerate(
        [(o, c) for o in ("bread", "carrot") for c in range(3) for _ in range(2)])]
    order = runs.balanced_order(meta)
    first3 = [meta[i]["grid_cell"] for i in order["bread"][:3]]
    assert first3 == [0, 1, 2]                      # one demo of every cell first
    assert sorted(order["bread"]) == list(range(6))
    assert all(meta[i]["object"] == "carrot" for i in order["carrot"])


def test_overrides_identity_and_budget(tmp_path):
    import ml_collections
    cfg = ml_collections.ConfigDict(dict(model=dict(refine="union"), loss=dict(use=True),
                                         train=dict(num_steps=10), data=dict(dir="d", name="n")))
    out = runs.with_overrides(cfg, {"model.refine": "none", "loss.use": False})
    assert (out.model.refine, out.loss.use, cfg.model.refine) == ("none", False, "union")
    with pytest.raises(KeyError, match="model.nope"):
        runs.with_overrides(cfg, {"model.nope": 1})
    ident = runs.run_identity(out, {"model.refine": "none"})
    runs.write_marker(str(tmp_path), dict(ident, finished=True))
    runs.check_identity(runs.read_marker(str(tmp_path)), ident, str(tmp_path))
    with pytest.raises(ValueError, match="another --runs"):
        runs.check_identity(runs.read_marker(str(tmp_path)), runs.run_identity(cfg, {}), "w")
    assert math.isinf(runs.Budget(0).left())
    with pytest.raises(runs.OutOfTime, match="run the same command again"):
        runs.Budget(1e-9).require(10, "training x")


def test_cells_on_disk_are_reused(tmp_path):
    work = tmp_path / "posa"
    p = runs.cell_path(str(work), "basic", 2)
    (work / "eval").mkdir(parents=True)
    json.dump(cell(1, 4), open(p, "w"))
    got = runs.evaluate_variant(None, str(work), ["basic"], 2, runs.Budget(1e-9), reserve=1e9)
    assert got["basic"]["successes"] == 1          # nothing evaluated, no budget needed


def test_mirror_records(tmp_path):
    src = tmp_path / "runs" / "posa"
    (src / "eval").mkdir(parents=True)
    (src / "checkpoints").mkdir()
    for f in ("experiment.json", "train_history.json", "eval/basic_t2.json",
              "checkpoints/big.bin"):
        (src / f).write_text("{}")
    n = runs.mirror_records(str(tmp_path / "runs"), str(tmp_path / "copy"))
    assert n == 3
    assert (tmp_path / "copy" / "posa" / "eval" / "basic_t2.json").is_file()
    assert not (tmp_path / "copy" / "posa" / "checkpoints").exists()


def test_figure_helpers():
    import numpy as np
    from experiments import figures
    # memory: time token, 2 cameras x 2x2 visual tokens, text, state
    w = np.array([0.1, 0.1, 0.0, 0.0, 0.2, 0.05, 0.05, 0.1, 0.2, 0.1, 0.1])
    got = figures.visual_attention(w, 2, (2, 2))
    assert got["maps"].shape == (2, 2, 2)
    assert got["maps"][0, 1, 1] == 0.2 and got["maps"][1, 1, 1] == 0.2
    assert (got["time"], got["other"]) == (0.1, pytest.approx(0.2))
    assert got["visual_share"] == pytest.approx(0.7)
    pooled = {"policies": {"posa": {"basic": {"trials": 2}}}, "seeds": [0, 1],
              "groups": {"posa": ["posa", "posa_s1"]},
              "runs": {"posa": {"basic": {"distance_curve": 1}}, "posa_s1": {}}}
    assert figures.first_seed_runs(pooled)["policies"] == {
        "posa (seed 0)": {"basic": {"distance_curve": 1}}}
    assert figures.first_seed_runs(results()) == results()   # one seed: as it is
    assert figures.first_close([False, False, True, True, False, True]) == 2
    assert figures.first_close([True, True]) is None   # closed from the start: no close event
    assert figures.find_sown({"a": {"b": {"cross_attn_weights": (5,)}}},
                             "cross_attn_weights") == 5


def test_seeds_parse_and_expand():
    assert runs.parse_seeds("3") == [0, 1, 2]
    assert runs.parse_seeds("2", base_seed=5) == [5, 6]
    assert runs.parse_seeds("0,4") == [0, 4]
    for bad in ("x", "0", "1,1", "-1,2"):
        with pytest.raises(ValueError, match="--seeds"):
            runs.parse_seeds(bad)
    per_run, groups = runs.seeded({"posa": {}, "uniform": {"model.refine": "none"}}, [0, 2])
    assert groups == {"posa": ["posa", "posa_s2"], "uniform": ["uniform", "uniform_s2"]}
    # the config's own seed keeps the name and overrides: older workdirs are reused as is
    assert per_run["posa"] == {} and per_run["posa_s2"] == {"seed": 2}
    assert per_run["uniform_s2"] == {"model.refine": "none", "seed": 2}
    _, groups = runs.seeded({"posa": {}}, [1, 2], base_seed=1)
    assert groups == {"posa": ["posa", "posa_s2"]}


def seeded_results(a_runs, b_runs):
    """Two variants' basic cells, one (successes, trials) pair per seed."""
    pols = {}
    for v, per_seed in (("posa", a_runs), ("uniform", b_runs)):
        for i, (k, n) in enumerate(per_seed):
            pols[v if i == 0 else f"{v}_s{i}"] = {"basic": cell(k, n), "other": cell(k, n)}
    groups = {v: [v] + [f"{v}_s{i}" for i in range(1, len(s))]
              for v, s in (("posa", a_runs), ("uniform", b_runs))}
    return tables.pool_seeds(dict(meta=dict(conditions=["basic"]), policies=pols), groups)


def test_pool_seeds_the_seed_aware_mark_and_the_seed_plot(tmp_path):
    res = seeded_results([(90, 100), (20, 100)], [(10, 100), (15, 100)])
    posa = res["policies"]["posa"]["basic"]
    assert (posa["successes"], posa["trials"]) == (110, 200)
    assert posa["ci95"] == pytest.approx(list(wilson(110, 200)))
    assert [s["run"] for s in posa["seeds"]] == ["posa", "posa_s1"]
    assert tables.seed_range(posa) == (0.2, 0.9)
    uni = res["policies"]["uniform"]["basic"]
    # pooled 55% vs 12.5% of 200: disjoint episode intervals, and the seed ranges [20, 90] and
    # [10, 15] are disjoint too -> marked
    assert tables.significant(posa["ci95"], uni["ci95"])
    assert tables.mark_vs(uni, posa) == "*"
    # one PosA seed as bad as the baseline: the seed ranges overlap -> not marked
    res2 = seeded_results([(90, 100), (12, 100)], [(10, 100), (15, 100)])
    p2, u2 = res2["policies"]["posa"]["basic"], res2["policies"]["uniform"]["basic"]
    assert tables.significant(p2["ci95"], u2["ci95"]) and tables.mark_vs(u2, p2) == ""
    md = tables.success_table(res2, labels={"posa": "PosA"})
    row = [ln for ln in md.splitlines() if ln.startswith("| uniform")][0]
    assert "12.5 [9, 18] (n=200; seeds 10-15) |" in row and "*" not in row
    assert "seed ranges do not overlap" in md
    # the average pools each seed over the conditions too
    avg = tables.pooled(list(res2["policies"]["posa"].values()))
    assert [s["trials"] for s in avg["seeds"]] == [200, 200]
    assert [s["successes"] for s in avg["seeds"]] == [180, 24]
    from experiments import paper_tables
    png = tmp_path / "t_seeds.png"
    assert paper_tables.seed_plot(res2, str(png)) and png.stat().st_size > 1000
    one_seed = seeded_results([(9, 10)], [(1, 10)])
    assert not paper_tables.seed_plot(one_seed, str(tmp_path / "none.png"))
    no_marks = tables.success_table(res, marks=False)
    assert "*" not in no_marks.replace("**", "") and "No significance marks" in no_marks


def test_cpu_seed_plot_groups_runs_by_variant(tmp_path):
    from notes.overfit_scenes import plot_cpu_seeds as P
    runs_ = {"posa": {}, "posa_s2": {}, "posa_s1": {}, "no_anchor_loss": {}, "wide_sigma_s1": {}}
    assert P.seed_groups(runs_) == {"posa": ["posa", "posa_s1", "posa_s2"],
                                    "no_anchor_loss": ["no_anchor_loss"],
                                    "wide_sigma": ["wide_sigma_s1"]}
    cl = [dict(successes=k, episodes=92, lifted_after_grasp=k * 3, grasped=60) for k in (3, 9)]
    res = {"device": "cpu", "runs": {"posa": {"closed_loop": cl[0]},
                                     "posa_s1": {"closed_loop": cl[1]}}}
    cells = P.measure_cells(res["runs"], P.seed_groups(res["runs"]), "successes", "episodes")
    assert (cells["posa"]["successes"], cells["posa"]["trials"]) == (12, 184)
    assert [s["run"] for s in cells["posa"]["seeds"]] == ["posa", "posa_s1"]
    src = tmp_path / "r.json"
    src.write_text(json.dumps(res))
    assert P.main(["--results", str(src)]) == 0
    assert (tmp_path / "r_seeds.png").stat().st_size > 1000
    src.write_text("{}")
    with pytest.raises(SystemExit, match="no 'runs' section"):
        P.main(["--results", str(src)])


def test_robustness_tables_from_diagnoses_on_disk(tmp_path, capsys):
    """robustness_cpu.py with every diagnosis already on disk: no rollout runs; the counts come
    from the diagnoses, pool over seeds, and the tables, JSON and plot are written."""
    from notes.overfit_scenes import robustness_cpu as R

    def diag(succ, grasped, n=8, change=None):
        return dict(commit="abc", demo_scene_change=change, demo_scenes_closed_loop=dict(
            episodes=n, success_rate=succ / n, gripper=dict(grasped_episodes=grasped / n)),
            demo_scenes_anchors=dict(task=dict(pairs=4, hit_rate=grasped / 8)))

    def near(d, on_distractor, closes=4):
        d["demo_scenes_closed_loop"]["close_nearest"] = dict(
            closes=closes, target=closes - on_distractor, distractor=on_distractor, neither=0)
        return d

    counts = {("t_posa", "cl"): (2, 6), ("t_posa_s1", "cl"): (1, 5),
              ("t_posa", "nd1"): (0, 3), ("t_posa_s1", "nd1"): (1, 2),
              ("t_uniform", "cl"): (3, 7), ("t_uniform_s1", "cl"): (2, 8),
              ("t_uniform", "nd1"): (3, 7), ("t_uniform_s1", "nd1"): (2, 7)}
    for (run, suffix), (k, g) in counts.items():
        (tmp_path / run).mkdir(exist_ok=True)
        d = near(diag(k, g), k) if suffix == "nd1" else diag(k, g)
        if run == "t_uniform_s1":  # a diagnosis from before the anchors were recorded
            del d["demo_scenes_anchors"]
        (tmp_path / f"{run}_{suffix}.json").write_text(json.dumps(d))
    out = tmp_path / "res" / "rob"
    args = ["--runs", str(tmp_path), "--data-dir", "unused", "--prefix", "t_", "--variants",
            "posa,uniform", "--seeds", "2", "--changes", "training_scene,new_distractors",
            "--out", str(out)]
    assert R.main(args) == 0
    res = json.loads((tmp_path / "res" / "rob.json").read_text())
    assert res["runs"] == {"posa": ["t_posa", "t_posa_s1"], "uniform": ["t_uniform",
                                                                      "t_uniform_s1"]}
    assert res["seconds_this_call"] == {}   # nothing was rolled out
    g = res["cells"]["grasped"]
    assert (g["posa"]["new_distractors"]["successes"], g["posa"]["new_distractors"]["trials"]) \
        == (5, 16)
    assert [s["successes"] for s in g["uniform"]["training_scene"]["seeds"]] == [7, 8]
    assert res["cells"]["success"]["posa"]["training_scene"]["successes"] == 3
    on = res["cells"][R.ON_DISTRACTOR]   # only where every seed's diagnosis recorded it
    assert list(on["posa"]) == ["new_distractors"] and on["posa"]["new_distractors"][
        "successes"] == 1 and on["uniform"]["new_distractors"]["trials"] == 8
    hits = res["cells"][R.TASK_HITS]
    assert [s["successes"] for s in hits["posa"]["new_distractors"]["seeds"]] == [2, 1]
    assert hits["uniform"] == {}   # one seed's diagnoses lack the maps: no uniform cells
    md = (tmp_path / "res" / "rob.md").read_text()
    assert "### grasped" in md and "new distractors" in md and "seeds 25-38" in md
    assert "Grasped in % with the 95% Wilson interval" in md
    assert (tmp_path / "res" / "rob.png").stat().st_size > 1000
    with pytest.raises(SystemExit):
        R.main(args[:-2] + ["--out", str(out), "--changes", "fog"])
    assert "unknown change(s) ['fog']" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        R.main(args + ["--seeds", "3"])   # no t_posa_s2
    assert "no trained run(s) ['t_posa_s2', 't_uniform_s2']" in capsys.readouterr().err
    for run, (k, n_grasped) in {"t_gate": (1, 8), "t_gate_s1": (0, 8)}.items():
        (tmp_path / run).mkdir()
        for suffix in ("cl", "nd1"):
            (tmp_path / f"{run}_{suffix}.json").write_text(json.dumps(near(diag(k, n_grasped), 0)))
    hist = [dict(step=k, anchor=k / 10) for k in range(1, 21)] + [dict(step=20, val_loss=0.7)]
    (tmp_path / "t_gate" / "train_history.json").write_text(json.dumps(hist))
    ref = str(tmp_path / "res" / "rob.json")
    new = lambda v, name: [*args[:7], v, *args[8:-1], str(out) + name, "--reference", ref]
    assert R.main(new("gate", "2")) == 0
    both = json.loads((tmp_path / "res" / "rob2.json").read_text())
    assert list(both["runs"]) == ["posa", "uniform", "gate"]
    assert both["cells"]["grasped"]["posa"] == g["posa"]   # the reference's cells, as they were
    assert both["cells"]["grasped"]["gate"]["new_distractors"]["successes"] == 16
    assert both["reference"]["commit"] == res["commit"]
    assert both["training"]["t_gate"] == dict(   # the anchor loss of the last 2 of 20 entries
        steps=20, val_loss=0.7, anchor_loss_last_tenth=pytest.approx(1.95))
    assert both["training"]["t_gate_s1"] is None and set(both["training"]) == {"t_gate",
                                                                                "t_gate_s1"}
    assert "against posa" in (tmp_path / "res" / "rob2.md").read_text()
    with pytest.raises(SystemExit, match=r"already holds variant\(s\) \['uniform'\]"):
        R.main(new("uniform", "3"))


def test_batch_parity_trains_with_the_callers_memory_settings():
    """The rejudging process does not preallocate the card; the trainings keep the caller's
    environment (batch 512's first allocations failed while the rejudging held 75% of it)."""
    from experiments.batch_parity import split_environments

    environ = {"PATH": "/bin", "XLA_FLAGS": "--x"}
    child = split_environments(environ)
    assert child == {"PATH": "/bin", "XLA_FLAGS": "--x"}
    assert environ["XLA_PYTHON_CLIENT_PREALLOCATE"] == "false"
    caller = {"XLA_PYTHON_CLIENT_PREALLOCATE": "true"}
    assert split_environments(caller)["XLA_PYTHON_CLIENT_PREALLOCATE"] == "true"
