"""Shared test setup: import posa_jax first so its XLA CPU flag is set before JAX starts, pick
MuJoCo's off-screen GL backend before anything imports mujoco, and give the session one fresh
persistent compilation cache (the pytest-xdist workers and the CLI subprocesses the tests start
inherit it through the environment), so a program compiled by one test is loaded by the next
instead of compiled again."""

import atexit
import os
import shutil
import tempfile

os.environ.setdefault("MUJOCO_GL", "osmesa")
# The suite compiles far more than it runs (tiny shapes, short rollouts), so XLA's CPU backend
# compiles at LLVM -O0 here: less than half the compile time for a slower run (the suite on the
# 2-core machine: pytest 857-889 s against 1164-1241 s; docs/timings.md). What is computed stays
# the same (no fast-math at either level), not every last bit: two programs that agree bit for
# bit at XLA's own level may not here (tests/test_train.py's SIGKILL test runs at that level).
# POSA_TEST_XLA_OPT=default keeps XLA's own level (another value: that level); a level already
# in XLA_FLAGS wins. The subprocesses the tests start inherit it.
_OPT = os.environ.get("POSA_TEST_XLA_OPT", "0")
if _OPT != "default" and "--xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "")
                               + f" --xla_backend_optimization_level={_OPT}").strip()
if "POSA_TEST_XLA_CACHE" not in os.environ:  # the first process (pytest-xdist: the controller)
    os.environ["POSA_TEST_XLA_CACHE"] = tempfile.mkdtemp(prefix="posa_test_xla_")
    os.environ["POSA_TEST_SHARED"] = tempfile.mkdtemp(prefix="posa_test_shared_")
    atexit.register(shutil.rmtree, os.environ["POSA_TEST_XLA_CACHE"], True)
    atexit.register(shutil.rmtree, os.environ["POSA_TEST_SHARED"], True)
os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ["POSA_TEST_XLA_CACHE"]

import posa_jax  # noqa: E402,F401  (sets XLA_FLAGS for MJX on CPU)
from posa_jax import compile_cache  # noqa: E402

compile_cache.enable()


import pytest  # noqa: E402


@pytest.fixture(scope="session")
def tiny_checkpoint():
    """A tiny-config run trained for 2 steps on 4 synthetic 32 px episodes (32 px matches the
    simulator at image_size=32), with relative action chunks (as in the GPU configs) so the
    loader, the statistics and ``LearnedPolicy`` run that path end to end; its dataset is
    ``<run>/../data``. Its world (``config.sim``) has one object slot, the target alone, so the
    MJX programs its users compile (diagnose's closed loop, the notebook) are the smaller ones.
    Trained once per session: the first pytest-xdist worker to ask trains it under a file lock
    in the session's shared folder, the others find it there (no test writes into it)."""
    import fcntl
    from posa_jax.train import train
    from tests.synthetic import tiny_run_config
    root = os.path.join(os.environ["POSA_TEST_SHARED"], "tiny_run")
    os.makedirs(root, exist_ok=True)
    done = os.path.join(root, "done")
    with open(os.path.join(root, "lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not os.path.exists(done):
            summary = train(tiny_run_config(os.path.join(root, "data")),
                            os.path.join(root, "run"), progress=False)
            assert summary["finished"]
            open(done, "w").close()
    return os.path.join(root, "run")


@pytest.fixture(scope="module")
def episodes():
    """``tests.synthetic.rlds_episode`` 0..4: random images and floats, unicode text."""
    from tests.synthetic import NUM_RLDS_EPISODES, rlds_episode
    return [rlds_episode(i) for i in range(NUM_RLDS_EPISODES)]


@pytest.fixture(scope="module")
def written(episodes, tmp_path_factory):
    """(data_dir, version folder) of ``episodes`` written as RLDS, 80/20 train/val."""
    from posa_jax.data import rlds
    data_dir = str(tmp_path_factory.mktemp("data"))
    path = rlds.write_episodes(episodes, data_dir, splits={"train": 0.8, "val": 0.2}, seed=3)
    return data_dir, path


@pytest.fixture(scope="module")
def env():
    """The default grasp world without rendering, for the physics and expert tests (a test file
    that needs another world defines its own ``env``)."""
    from posa_jax.sim import defaults, env as env_lib
    cfg = defaults.sim_config()
    cfg.render = False
    return env_lib.GraspEnv(cfg)


_COMPILE_SECONDS = [0.0]   # XLA backend compiles of this process, summed (the timeline's)
_COMPILES: dict = {}       # the same by program name, since the last test


def _count_compile(event: str, seconds: float, fun_name: str = "?", **_) -> None:
    if event == "/jax/core/compile/backend_compile_duration":
        _COMPILE_SECONDS[0] += seconds
        _COMPILES[fun_name] = _COMPILES.get(fun_name, 0.0) + seconds


if os.environ.get("POSA_TEST_TIMELINE"):
    import jax.monitoring  # noqa: E402
    jax.monitoring.register_event_duration_secs_listener(_count_compile)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """With POSA_TEST_TIMELINE=FILE, one JSON line per test (worker, test, start, end: setup,
    call and teardown together; compile_s: its XLA compiles in this process, not in the
    subprocesses it starts), to see how the two CI workers share the suite and where it
    compiles; compiles: the programs that took a second or more, by name)."""
    import json
    import time
    t0, c0 = time.time(), _COMPILE_SECONDS[0]
    _COMPILES.clear()
    yield
    path = os.environ.get("POSA_TEST_TIMELINE")
    if path:
        named = {k: round(v, 2) for k, v in _COMPILES.items() if v >= 1.0}
        with open(path, "a") as f:
            f.write(json.dumps(dict(worker=os.environ.get("PYTEST_XDIST_WORKER", "main"),
                                    test=item.nodeid, start=t0, end=time.time(),
                                    compile_s=round(_COMPILE_SECONDS[0] - c0, 2),
                                    compiles=named)) + "\n")
