"""`python -m posa_jax.train` on a small synthetic RLDS dataset: resume after SIGKILL is
bit-identical, half-written checkpoints are skipped, NaN stops cleanly, bad input is named."""

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from posa_jax import checkpoint as ckpt_lib
from posa_jax.data import rlds
from tests.synthetic import make_episodes
from tests.test_policy import load_config

ROOT = pathlib.Path(__file__).resolve().parents[1]
STEPS = 40


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    rlds.write_episodes(make_episodes(8, length=30), str(d), splits={"train": 0.75, "val": 0.25})
    return str(d)


def cli(workdir, data_dir, *extra):
    return [sys.executable, "-m", "posa_jax.train", "--config", str(ROOT / "configs/tiny.py"),
            "--workdir", str(workdir), f"--config.data.dir={data_dir}",
            f"--config.train.num_steps={STEPS}", "--config.train.checkpoint_every=10",
            "--config.train.val_every=20", "--config.train.val_batches=1",
            "--config.train.log_every=5", "--config.data.prefetch=0", *extra]


def run(cmd, **kw):
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900, **kw)


def final_params(workdir):
    _, params, _ = ckpt_lib.load_export(str(workdir))
    return params


def test_resume_after_sigkill_is_bit_identical(tmp_path, data_dir):
    ref = run(cli(tmp_path / "ref", data_dir))
    assert ref.returncode == 0, ref.stderr[-3000:]

    work = tmp_path / "killed"
    proc = subprocess.Popen(cli(work, data_dir), cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    ckpt10 = work / "checkpoints" / "10"
    deadline = time.time() + 600
    while not ckpt10.is_dir() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    assert not (work / "export").exists()

    again = run(cli(work, data_dir))
    assert again.returncode == 0, again.stderr[-3000:]
    assert "resumed" in again.stderr
    a, b = final_params(tmp_path / "ref"), final_params(work)
    leaves_a, leaves_b = [np.asarray(x) for x in jax_leaves(a)], [np.asarray(x) for x in
                                                                  jax_leaves(b)]
    assert len(leaves_a) == len(leaves_b)
    assert all(np.array_equal(x, y) for x, y in zip(leaves_a, leaves_b))
    # the run wrote its resolved config, stats, TensorBoard events and a best checkpoint
    assert (work / "config.json").is_file() and (work / "norm_stats.json").is_file()
    assert any(p.name.startswith("events") for p in (work / "tb").iterdir())
    assert any((work / "best").iterdir())

    # A crash in the middle of a later save leaves a temporary folder: never restored.
    partial = work / "checkpoints" / "50.orbax-checkpoint-tmp-1765700000000000"
    (partial / "state").mkdir(parents=True)
    (partial / "state" / "garbage").write_bytes(b"\0" * 10)
    ck = ckpt_lib.RunCheckpoints(str(work))
    assert ck.latest_step() == STEPS
    ck.close()


def jax_leaves(tree):
    import jax
    return jax.tree.leaves(tree)


def test_nan_loss_stops_with_step_and_last_checkpoint(tmp_path, data_dir):
    out = run(cli(tmp_path / "nan", data_dir, "--config.optim.lr=1e30",
                  "--config.train.checkpoint_every=1"))
    assert out.returncode != 0
    assert "NonFiniteLoss" in out.stderr and "Last good checkpoint: step" in out.stderr
    ck = ckpt_lib.RunCheckpoints(str(tmp_path / "nan"))
    assert ck.latest_step() is not None  # what was saved is intact and listed
    ck.close()


def test_bad_inputs(tmp_path, data_dir):
    from posa_jax.train import train
    cfg = load_config("tiny")
    cfg.data.dir = str(tmp_path / "empty")
    os.makedirs(cfg.data.dir)
    with pytest.raises(FileNotFoundError, match="posa_jax.data.generate"):
        train(cfg, str(tmp_path / "w0"), progress=False)
    cfg = load_config("tiny")
    cfg.data.dir = data_dir
    cfg.model.image_size = 64
    cfg.model.clip_vision.image_size = cfg.model.dino.image_size = 64
    with pytest.raises(ValueError, match="image size: dataset 32x32, config 64x64"):
        train(cfg, str(tmp_path / "w1"), progress=False)
    # a workdir trained with another architecture is refused before anything is written
    cfg = load_config("tiny")
    cfg.data.dir = data_dir
    ckpt_lib.prepare_workdir(str(tmp_path / "w2"), cfg, {"note": "stats"})
    cfg.model.flow.depth = 3
    before = (tmp_path / "w2" / "config.json").read_text()
    with pytest.raises(ValueError, match="model.flow.depth: checkpoint 2 vs config 3"):
        train(cfg, str(tmp_path / "w2"), progress=False)
    assert (tmp_path / "w2" / "config.json").read_text() == before
    # a workdir made before a model key existed resumes when the key is at its default; other
    # sections may change and are listed
    saved = json.loads((tmp_path / "w2" / "config.json").read_text())
    del saved["model"]["chunk_step_stats"]
    (tmp_path / "w2" / "config.json").write_text(json.dumps(saved))
    cfg = load_config("tiny")
    cfg.data.dir = data_dir
    cfg.loss.flow_time_mirror = not cfg.loss.flow_time_mirror
    changed = ckpt_lib.prepare_workdir(str(tmp_path / "w2"), cfg, {"note": "stats"})
    assert changed == [f"loss.flow_time_mirror: checkpoint {not cfg.loss.flow_time_mirror!r} "
                       f"vs config {cfg.loss.flow_time_mirror!r}"]
    # statistics of another dataset are refused before anything is written
    files = {f: (tmp_path / "w2" / f).read_text() for f in ("config.json", "norm_stats.json")}
    with pytest.raises(ValueError, match="statistics differ from .*norm_stats.json"):
        ckpt_lib.prepare_workdir(str(tmp_path / "w2"), cfg, {"note": "other stats"})
    assert files == {f: (tmp_path / "w2" / f).read_text() for f in files}
    (tmp_path / "w2" / "config.json").write_text(json.dumps(saved))    # the key missing again
    cfg.model.chunk_step_stats, cfg.model.relative_actions = True, True
    with pytest.raises(ValueError, match="model.chunk_step_stats: checkpoint '<missing>' vs "
                                         "config True"):
        ckpt_lib.prepare_workdir(str(tmp_path / "w2"), cfg, {"note": "stats"})
    out = run(cli(tmp_path / "w3", data_dir, "--config.train.batchsize=4"))
    assert out.returncode != 0 and "batchsize" in out.stderr


def test_data_parallel_on_4_fake_devices_then_resume_on_1(tmp_path, data_dir):
    """The same command on 4 (fake CPU) devices: the batch is split over the data mesh, the
    checkpoint is written once, and a 1-device run restores it and carries on."""
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") +
                        " --xla_force_host_platform_device_count=4").strip()
    work = tmp_path / "dp"
    four = run(cli(work, data_dir, "--config.train.num_steps=10",
                   "--config.train.checkpoint_every=10"), env=env)
    assert four.returncode == 0, four.stderr[-3000:]
    assert '"devices": 4' in four.stdout
    assert sorted(p.name for p in (work / "checkpoints").iterdir()) == ["10"]
    # ... and a time budget stops it early with a checkpoint (one training across several
    # device calls): the first step after resuming already exceeds 1 ms.
    one = run(cli(work, data_dir, "--config.train.num_steps=12",
                  "--config.train.checkpoint_every=12", "--config.train.max_seconds=0.001"))
    assert one.returncode == 0, one.stderr[-3000:]
    assert "resumed" in one.stderr and '"devices": 1' in one.stdout
    assert "stopped at step 11" in one.stderr and '"finished": false' in one.stdout
    assert (work / "checkpoints" / "11").is_dir()
    bad = run(cli(tmp_path / "odd", data_dir, "--config.train.batch_size=6"), env=env)
    assert bad.returncode != 0 and "not divisible by the 4 devices" in bad.stderr
