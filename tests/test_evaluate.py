"""The evaluation harness on CPU: it tells the expert (>= 90%) from a random policy (0%)
through the same compiled path, keeps its seeds apart from generation, and refuses bad input
before compiling."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from posa_jax import evaluate as E, loading
from posa_jax.sim import grasp_trials, objects, scene as scene_lib
from posa_jax.sim.defaults import sim_config
from posa_jax.sim.env import GraspEnv

TRIALS = 2  # episodes per training object


@pytest.fixture(scope="module")
def env():
    """32 px, one object slot (the target alone): the smallest rollouts to compile and run; the
    harness is the same at any number of slots (overrides conftest's ``env``)."""
    cfg = sim_config()
    cfg.image_size, cfg.num_slots = 32, 1
    return GraspEnv(cfg)


@pytest.fixture(scope="module")
def evaluator(env):
    return E.Evaluator(env, int(env.cfg.episode_length), max_batch=0)


def run(evaluator, env, spec):
    r = loading.resolve_policy(spec, env, 10)
    metrics, _ = evaluator.run(r.policy, r.arch_key, r.params, r.tokenizer, "basic", TRIALS)
    return metrics


@pytest.fixture(scope="module")
def expert(evaluator, env):
    """The expert's per-episode metrics on the module's trials (one rollout for the tests)."""
    return run(evaluator, env, "expert")


def test_expert_succeeds_and_random_fails_through_the_same_path(evaluator, env, expert):
    n = expert["success"].size
    assert n == TRIALS * len(objects.TRAIN_NAMES)
    assert expert["success"].mean() >= 0.9, expert["success"]
    assert np.isfinite(expert["steps_to_success"][expert["success"]]).all()
    assert (expert["path_length"][expert["success"]] > 0.05).all()
    # the distance to the grasp point shrinks for the expert
    d = expert["dist"]
    assert np.median(d[-1]) < 0.5 * np.median(d[0])
    rand = run(evaluator, env, "random")
    assert rand["success"].sum() == 0
    summary = E.summarize(expert, None, 1.0)
    lo, hi = summary["ci95"]
    assert lo <= summary["success_rate"] <= hi


def test_eval_seeds_are_disjoint_from_generation_seeds():
    gen = [s for _, _, s in scene_lib.protocol(["bread", "carrot"])]
    lo, hi = scene_lib.TRAIN_SEEDS
    assert min(gen) >= lo and max(gen) < hi
    for cond in scene_lib.CONDITIONS:
        ev = grasp_trials.eval_seeds(cond, 1000)
        assert not set(ev.tolist()) & set(range(lo, hi))
    blocks = [set(grasp_trials.eval_seeds(c, 500).tolist()) for c in scene_lib.CONDITIONS]
    assert sum(len(b) for b in blocks) == len(set().union(*blocks))
    with pytest.raises(ValueError, match="eval seeds must lie"):
        scene_lib.check_seeds([5], "eval")


def test_the_videos_show_the_evaluated_objects(env):
    """The recorded episodes are drawn from the objects the cells are judged on (the quickstart,
    judged on bread and carrot, once filmed a water bottle)."""
    scenes, _, names, idx = grasp_trials.video_trials(env, "basic", ("carrot", "bread"), 5)
    assert sorted(names) == ["bread", "carrot"] and idx.tolist() == [0, 1]
    assert sorted(np.asarray(scenes.obj_id[:, 0]).tolist()) == sorted(
        objects.index_of(n) for n in ("bread", "carrot"))
    _, _, names, idx = grasp_trials.video_trials(env, "basic", ("carrot",), 1)
    assert names == ["carrot"] and idx.tolist() == [0]


def test_bad_input_is_refused_before_compiling(tmp_path, env):
    with pytest.raises(ValueError, match="valid: basic, unseen_background"):
        E.parse_conditions("basic,foggy")
    from tests.synthetic import load_config
    cfg = load_config("tiny")
    cfg.model.image_size = 64
    cfg.model.num_cameras = 1
    folder = tmp_path / "run" / "export"
    os.makedirs(folder)
    (folder / "config.json").write_text(cfg.to_json())
    with pytest.raises(ValueError, match="model.num_cameras: checkpoint 1 vs env 2") as err:
        loading.resolve_policy(str(tmp_path / "run"), env, 10)
    assert "model.image_size: checkpoint 64 vs env 32" in str(err.value)
    with pytest.raises(FileNotFoundError, match="not a trained run"):
        loading.resolve_policy(str(tmp_path), env, 10)


def test_results_table_and_plots(tmp_path, expert):
    from posa_jax import viz
    res = dict(meta=dict(conditions=["basic"]), policies={"expert": {
        "basic": E.summarize(expert, None, 1.0)}})
    json.dumps(res)
    table = viz.results_table(res)
    assert "| expert |" in table and "[" in table
    viz.distance_curves(res, str(tmp_path / "d.png"))
    assert (tmp_path / "d.png").stat().st_size > 1000


def test_task_stage_table_through_the_cli(tmp_path):
    """``--tasks``: a stage table (results.json + results.md) for a policy on a task, seeds from
    the task's evaluation block; an unknown task name fails before anything compiles."""
    from posa_jax import task_eval
    from tests.synthetic import load_config

    cfg = load_config("quickstart")
    with pytest.raises(ValueError, match="unknown task 'stack'; valid: box_long"):
        task_eval.evaluate_tasks(cfg, ["random"], ["stack"], 2, str(tmp_path / "x"))
    assert not (tmp_path / "x").exists()
    out = tmp_path / "eval"
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.run([sys.executable, "-m", "posa_jax.evaluate", "--config",
                           "configs/quickstart.py", "--checkpoint", "random", "--tasks",
                           "place_side", "--trials", "2", "--output", str(out),
                           "--config.sim.num_slots=1"],  # place_side's one object: smallest
                          cwd=root, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads((out / "results.json").read_text())
    cell = res["results"]["random"]["place_side"]
    assert cell["trials"] == 2 and cell["overall"]["rate"] == 0.0
    assert set(cell["stages"]) == {"pick_up", "at_side"}
    assert res["meta"]["commit"] and res["meta"]["device"]
    assert "| random | 0.0 | 0.0 | 0.0 | 2 |" in (out / "results.md").read_text()


def test_the_evaluation_films_its_own_first_episode(tiny_checkpoint, tmp_path):
    """With ``videos``, the first condition's rollout records the filmed episode on the way (no
    rollout of its own): one GIF of an evaluated object, as long as its episode, and the same
    cells as an evaluation that films nothing."""
    import imageio.v2 as imageio
    from posa_jax import evaluate as E
    from posa_jax.config import eval_defaults
    from tests.synthetic import tiny_run_config
    cfg = tiny_run_config(str(tmp_path / "data"))
    cfg.eval = eval_defaults()
    cfg.eval.objects, cfg.eval.max_batch = ("bread",), 0
    cfg.sim.episode_length = 20       # the paper-table test's rollout: batch 1, 20 steps
    filmed = E.evaluate(cfg, [tiny_checkpoint], ["basic"], 1, str(tmp_path / "a"), videos=1)
    plain = E.evaluate(cfg, [tiny_checkpoint], ["basic"], 1, str(tmp_path / "b"), videos=0)
    gifs = sorted((tmp_path / "a" / "videos").glob("*.gif"))
    assert [g.name for g in gifs] == ["run_0_bread.gif"]
    assert not (tmp_path / "b" / "videos").exists()
    assert 1 <= len(imageio.mimread(gifs[0])) <= 20
    a, b = filmed["policies"]["run"]["basic"], plain["policies"]["run"]["basic"]
    assert a["successes"] == b["successes"] and a["per_object"] == b["per_object"]
    np.testing.assert_allclose(a["distance_curve"]["median"], b["distance_curve"]["median"],
                               atol=1e-5)
