"""`python -m posa_jax.train` on a small synthetic RLDS dataset: resume after SIGKILL is
bit-identical (and the device-resident split trains as the host loader does), half-written
checkpoints are skipped, NaN stops cleanly, bad input is named."""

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
from tests.synthetic import load_config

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


def test_dispatch_lengths_closed_form():
    """Four steps per dispatch where a 4-aligned block ends before the next checkpoint (every
    10) and the end (at 22), single steps elsewhere."""
    from posa_jax.train import dispatch_length
    lengths, step = [], 0
    while step < 22:
        lengths.append(dispatch_length(step, 22, 4, 10))
        step += lengths[-1]
    assert lengths == [4, 4, 1, 1, 1, 1, 4, 4, 1, 1]
    assert {dispatch_length(s, 22, 1, 10) for s in range(22)} == {1}


def test_the_loop_never_reads_the_dispatch_just_queued():
    """The train loop's reads, replayed with its own rules (``dispatch_length``,
    ``unread_rows``): between checkpoints the host reads only rows of dispatches that have
    another queued behind them, at least ``lag`` steps late; at 1 step per dispatch the lag
    is as configured."""
    from posa_jax.train import dispatch_length, unread_rows
    for k, lag in ((4, 2), (4, 4), (8, 4), (1, 4)):
        pending, step, dispatch = [], 0, 0
        while step < 40:
            n = dispatch_length(step, 40, k, 20)
            pending += [(dispatch, step + i) for i in range(n)]
            step += n
            keep = unread_rows(lag, n)
            cut = max(0, len(pending) - keep)
            read, pending = pending[:cut], pending[cut:]
            assert all(d < dispatch for d, _ in read), (k, lag, step)
            assert all(s < step - lag + 1 for _, s in read), (k, lag, step)
            if k == 1:
                assert len(pending) == min(lag, step % 20 or 20)
            if step % 20 == 0:
                pending = []  # a checkpoint reads everything
            dispatch += 1
    assert unread_rows(4, 8) == 8 and unread_rows(4, 1) == 4


def test_a_larger_batch_keeps_the_schedule_in_samples():
    """lr x4 (linear) or x2 (sqrt), warm-ups / 4, EMA decay ^ 4 at batch 256 against a
    reference of 64; the result resolves to itself; no reference: nothing changes."""
    import math

    from posa_jax.config import base_config, validate_config
    from posa_jax.train import scale_to_batch
    cfg = base_config()
    cfg.optim.update(lr=1e-3, warmup_steps=100, anchor_warmup_steps=0, reference_batch=64)
    cfg.train.ema_decay = 0.999
    scale_to_batch(cfg, 256)
    assert math.isclose(cfg.optim.lr, 4e-3) and cfg.optim.warmup_steps == 25
    assert cfg.optim.anchor_warmup_steps == 0 and math.isclose(cfg.train.ema_decay, 0.999 ** 4)
    assert cfg.optim.reference_batch == 256
    again = cfg.copy_and_resolve_references()
    scale_to_batch(again, 256)
    assert again.to_dict() == cfg.to_dict()
    cfg = base_config()
    cfg.optim.update(lr=1e-3, warmup_steps=3, reference_batch=64, lr_scaling="sqrt")
    scale_to_batch(cfg, 256)
    assert math.isclose(cfg.optim.lr, 2e-3) and cfg.optim.warmup_steps == 1
    untouched = base_config()
    scale_to_batch(untouched, 256)
    assert untouched.to_dict() == base_config().to_dict()
    untouched.optim.lr_scaling = "cube"
    with pytest.raises(ValueError, match="lr_scaling='cube'; valid: 'linear', 'sqrt'"):
        validate_config(untouched)


def test_resume_after_sigkill_is_bit_identical(tmp_path, data_dir):
    """The reference run reads its windows with the host loader (the CPU default); the killed
    run and its resume read the split resident on the device. All three take four steps per
    dispatch where the checkpoints allow (``lax.scan``) and single steps elsewhere, so they run
    the same programs at the suite's level: the same final weights, bit for bit. (The scan and
    the single step are two programs: at -O0 four single steps end 6e-4 away after 40 steps,
    which is why every run here dispatches alike.)"""
    dispatch = ["--config.train.steps_per_dispatch=4"]
    ref = run(cli(tmp_path / "ref", data_dir, *dispatch))
    assert ref.returncode == 0, ref.stderr[-3000:]
    assert "the host loader (no accelerator memory" in ref.stderr
    resident = ["--config.data.loader=device", *dispatch]

    work = tmp_path / "killed"
    proc = subprocess.Popen(cli(work, data_dir, *resident), cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    ckpt10 = work / "checkpoints" / "10"
    deadline = time.time() + 600
    while not ckpt10.is_dir() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run ended before it could be killed"
    assert not (work / "export").exists()

    again = run(cli(work, data_dir, *resident))
    assert again.returncode == 0, again.stderr[-3000:]
    assert "resumed" in again.stderr and "the device loader" in again.stderr
    assert "first step done" in again.stderr
    # the first step's time, phase by phase: a fresh run makes its params while its step
    # compiles; a resumed one restores the state and makes none
    fresh = json.loads(ref.stdout)["startup_seconds"]
    assert list(fresh) == ["start", "data", "restore", "first_batch", "params", "state",
                           "compile", "first_step"]
    summary = json.loads(again.stdout)
    phases = summary["startup_seconds"]
    assert list(phases) == ["start", "data", "restore", "first_batch", "compile", "first_step"]
    assert list(phases.values()) == sorted(phases.values())
    assert phases["first_step"] == summary["first_step_seconds"]
    assert summary["startup_compiles"]["backend_programs"] >= 1
    # the step was lowered and compiled on its thread once the first batch was read
    times = summary["step_compile_seconds"]
    assert phases["first_batch"] <= times["lowered"] <= times["compiled"] <= phases["compile"]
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
    cfg = load_config("tiny")
    cfg.data.dir = data_dir
    cfg.data.loader = "gpu"
    with pytest.raises(ValueError, match="config.data.loader='gpu'; valid: auto, host, device"):
        train(cfg, str(tmp_path / "w1"), progress=False)
    cfg.data.loader, cfg.data.device_budget_gb = "device", 1e-6  # the split needs ~0.01 GB
    with pytest.raises(ValueError, match="over the device budget of 0.00 GB; set "
                                         "config.data.loader='host'"):
        train(cfg, str(tmp_path / "w1"), progress=False)
    assert sorted(p.name for p in (tmp_path / "w1").iterdir()) == [".lock"]  # nothing written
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
    # the layers scanned or not: the same parameters, so the same workdir resumes
    cfg.model.scan_layers = not cfg.model.scan_layers
    ckpt_lib.prepare_workdir(str(tmp_path / "w2"), cfg, {"note": "stats"})
    # and the projections fused or not
    cfg.model.fused_qkv = not cfg.model.fused_qkv
    ckpt_lib.prepare_workdir(str(tmp_path / "w2"), cfg, {"note": "stats"})
    # and the tokens padded once or in each attention
    cfg.model.token_multiple = 1
    ckpt_lib.prepare_workdir(str(tmp_path / "w2"), cfg, {"note": "stats"})
    # so does another attention kernel (how the same attention is computed)
    cfg.model.clip_vision.attention_impl = cfg.model.flow.attention_impl = "cudnn"
    ckpt_lib.prepare_workdir(str(tmp_path / "w2"), cfg, {"note": "stats"})
    # a workdir from before the flat optimizer state holds the per-leaf one: refused, with
    # the flag that resumes it
    old = json.loads((tmp_path / "w2" / "config.json").read_text())
    del old["optim"]["flat"]
    (tmp_path / "w2" / "config.json").write_text(json.dumps(old))
    cfg.optim.flat = True
    with pytest.raises(ValueError, match=r"optim.flat: checkpoint False vs config True .*"
                                         r"--config.optim.flat=False"):
        ckpt_lib.prepare_workdir(str(tmp_path / "w2"), cfg, {"note": "stats"})
    cfg.optim.flat = False
    ckpt_lib.prepare_workdir(str(tmp_path / "w2"), cfg, {"note": "stats"})
    (tmp_path / "w2" / "config.json").write_text(json.dumps(saved))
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


@pytest.fixture(scope="module")
def trained_20(tmp_path_factory, data_dir):
    """A workdir trained for 20 steps (checkpoints 10 and 20, best, export, history); tests
    copy it before they damage it."""
    work = tmp_path_factory.mktemp("trained") / "w"
    out = run(cli(work, data_dir, "--config.train.num_steps=20"))
    assert out.returncode == 0, out.stderr[-2000:]
    return work


def copy_workdir(src, dst):
    import shutil
    shutil.copytree(src, dst)
    (dst / ".lock").unlink(missing_ok=True)
    return dst


def tree_bytes(folder):
    """{relative path: bytes} of every file under ``folder`` (empty when it does not exist)."""
    folder = pathlib.Path(folder)
    if not folder.exists():
        return {}
    if folder.is_file():
        return {folder.name: folder.read_bytes()}
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


def test_a_second_trainer_on_a_locked_workdir_exits_at_once(tmp_path, data_dir):
    """While one process holds the workdir, `train` stops within seconds, names the holder in
    one line (no traceback) and writes nothing; once the holder is gone, it trains."""
    work = tmp_path / "locked"
    with ckpt_lib.WorkdirLock(str(work)):
        t0 = time.time()
        out = run(cli(work, data_dir))
        took = time.time() - t0
    assert out.returncode == 3, out.stderr[-2000:]
    assert f"in use by another training (pid {os.getpid()} on host" in out.stderr
    assert "Traceback" not in out.stderr and took < 120
    assert sorted(p.name for p in work.iterdir()) == [".lock"]


def test_an_unreadable_latest_checkpoint_falls_back_to_the_one_before(tmp_path, data_dir,
                                                                      trained_20):
    """A state file cut short: one line names the step and the command to move it aside, the
    run resumes from the previous step, skips saving over the bad one, and leaves it byte for
    byte as it was; config.json is not rewritten by a run whose restore fails; with
    ``train.strict_resume`` the run stops instead, in one line. (The workdir also holds a
    stale lock file from a process that is gone: it does not block.)"""
    work = copy_workdir(trained_20, tmp_path / "cut")
    (work / ".lock").write_text("pid 999999 on host gone, since long ago\n")  # stale: no block
    bad = work / "checkpoints" / "20"
    biggest = max((p for p in bad.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    biggest.write_bytes(biggest.read_bytes()[: biggest.stat().st_size // 3])
    before = tree_bytes(bad)
    config_before = (work / "config.json").read_bytes()

    strict = run(cli(work, data_dir, "--config.train.num_steps=30",
                     "--config.train.strict_resume=True", "--config.loss.lam=0.5"))
    assert strict.returncode == 3, strict.stderr[-2000:]
    assert "checkpoint step 20" in strict.stderr and f"mv {bad} {bad}.unreadable" in strict.stderr
    assert "Traceback" not in strict.stderr
    assert (work / "config.json").read_bytes() == config_before

    out = run(cli(work, data_dir, "--config.train.num_steps=30"))
    assert out.returncode == 0, out.stderr[-2000:]
    assert "checkpoint step 20 is unreadable" in out.stderr and "Traceback" not in out.stderr
    assert "resumed" in out.stderr and "at step 10" in out.stderr
    assert "not saving step 20" in out.stderr
    assert tree_bytes(bad) == before
    ck = ckpt_lib.RunCheckpoints(str(work))
    assert ck.latest_step() == 30
    ck.close()


def test_the_aborted_read_filter_passes_every_other_unraisable_error(monkeypatch):
    """Only the aftermath of an aborted restore is dropped: TensorStore's late callbacks into
    orbax's closed event loop and asyncio's records of the failed reads."""
    seen = []
    monkeypatch.setattr(sys, "unraisablehook", lambda u: seen.append(u.exc_value))
    ckpt_lib._drop_closed_loop_callbacks()
    ckpt_lib._drop_closed_loop_callbacks()  # installed once
    for exc in (RuntimeError("Event loop is closed"), RuntimeError("other"), ValueError("x")):
        sys.unraisablehook(type("U", (), {"exc_value": exc, "object": None})())
    assert [str(e) for e in seen] == ["other", "x"]
    import logging
    rec = lambda msg: logging.LogRecord("asyncio", logging.ERROR, "", 0, msg, None, None)
    assert not ckpt_lib._drop_unretrieved_read_errors(rec(
        "Future exception was never retrieved ... Error reading 'a' in OCDBT database at ..."))
    assert ckpt_lib._drop_unretrieved_read_errors(rec("Future exception was never retrieved"))
    assert ckpt_lib._drop_unretrieved_read_errors(rec("Executing <Task> took 0.2 seconds"))


def test_an_unwritable_checkpoints_folder_fails_before_the_first_step(tmp_path, data_dir,
                                                                      trained_20):
    """A run that could not save stops before training, in one line naming the folder, and
    leaves best/, the export, the history and the config byte-identical."""
    work = copy_workdir(trained_20, tmp_path / "ro")
    keep = ("best", "export", "train_history.json", "config.json")
    before = {k: tree_bytes(work / k) for k in keep}
    ckpts = work / "checkpoints"
    if os.geteuid() == 0:   # root writes through permission bits: put a file in the way
        import shutil
        shutil.rmtree(ckpts)
        ckpts.write_text("not a folder")
    else:
        ckpts.chmod(0o555)
    try:
        out = run(cli(work, data_dir, "--config.train.num_steps=30"))
    finally:
        if ckpts.is_dir():
            ckpts.chmod(0o755)
    assert out.returncode == 3, out.stderr[-2000:]
    assert f"cannot write in {ckpts}" in out.stderr and "Traceback" not in out.stderr
    assert "train:" not in out.stderr           # no step ran (no progress bar)
    assert {k: tree_bytes(work / k) for k in keep} == before


def test_a_sim_image_size_unlike_the_model_is_refused(tmp_path, data_dir):
    from posa_jax.sim.defaults import sim_config
    from posa_jax.train import train
    cfg = load_config("tiny")
    cfg.data.dir = data_dir
    cfg.sim = sim_config()
    cfg.sim.image_size = 48
    with pytest.raises(ValueError, match="config.sim.image_size=48 differs from "
                                         "config.model.image_size=32"):
        train(cfg, str(tmp_path / "sim"), progress=False)
    assert not (tmp_path / "sim").exists()
    out = run([sys.executable, "-m", "posa_jax.train", "--config",
               str(ROOT / "configs/quickstart.py"), "--workdir", str(tmp_path / "sim"),
               "--config.sim.image_size=64"])
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "config.sim.image_size=64 differs from config.model.image_size=48" in out.stderr
    assert not (tmp_path / "sim").exists()


def test_a_damaged_dataset_stops_the_run_naming_the_episode(tmp_path, data_dir):
    """Bytes overwritten in the train file: the run stops at the first bad read with the
    split, episode and file in one line; with ``data.skip_bad_episodes`` it names each episode
    it leaves out and trains on the rest."""
    import shutil
    from posa_jax.data.check import check
    copy = tmp_path / "data"
    shard = None
    for frac in (0.5, 0.3, 0.7, 0.2, 0.8, 0.1, 0.9):   # where only some episodes break
        shutil.rmtree(copy, ignore_errors=True)
        shutil.copytree(data_dir, copy)
        shard = next(copy.rglob("*-train.array_record-*"))
        raw = bytearray(shard.read_bytes())
        at = int(len(raw) * frac)
        raw[at: at + 64] = b"\xff" * 64
        shard.write_bytes(bytes(raw))
        bad = [b for b in check(str(copy), progress=False)["bad"] if b["split"] == "train"]
        if 0 < len(bad) < 4:
            break
    assert 0 < len(bad) < 4, "no corruption that leaves some episodes readable"
    out = run(cli(tmp_path / "bad", str(copy), "--config.train.num_steps=10"))
    assert out.returncode == 3, out.stderr[-2000:]
    assert "cannot read episode" in out.stderr and "of split 'train'" in out.stderr
    assert str(shard) in out.stderr and "Traceback" not in out.stderr
    skip = run(cli(tmp_path / "skip", str(copy), "--config.train.num_steps=10",
                   "--config.data.skip_bad_episodes=True"))
    assert skip.returncode == 0, skip.stderr[-2000:]
    assert skip.stderr.count("[train] skipping train episode") == len(bad)
