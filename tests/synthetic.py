"""Test helpers: RLDS round-trip episodes and a tiny run config; the synthetic episodes and
batches themselves live in ``posa_jax.data.synthetic`` (the benchmarks use them too)."""

from __future__ import annotations

import json
import os

import numpy as np

from posa_jax.data import rlds
from posa_jax.data.synthetic import (INSTRUCTIONS, intrinsics, look_at,  # noqa: F401
                                     make_batch, make_episodes, project)

# ------------------------------------------------------------- RLDS round-trip episodes
RLDS_SIZE = 16
NUM_RLDS_EPISODES = 5


def rlds_episode(i: int, length: int | None = None, size: int = RLDS_SIZE) -> dict:
    """A synthetic episode: random images and floats, gripper closes at T/3, opens at 2T/3."""
    rng = np.random.default_rng(100 + i)
    length = 36 + 2 * i if length is None else length
    closed = np.zeros((length,), bool)
    closed[length // 3: 2 * length // 3] = True
    steps = np.arange(length)

    def normal(*shape):
        return rng.normal(size=shape).astype(np.float32)

    return {
        "head_image": rng.integers(0, 256, (length, size, size, 3), dtype=np.uint8),
        "wrist_image": rng.integers(0, 256, (length, size, size, 3), dtype=np.uint8),
        "state": normal(length, 17) * 0.5 + 1.0, "ee_pos": normal(length, 3),
        "gripper_closed": closed, "cam_K": normal(length, 2, 3, 3),
        "cam_pose": normal(length, 2, 4, 4), "action": normal(length, 17) * 2.0 - 0.5,
        "reward": (steps == length - 1).astype(np.float32),
        "discount": np.linspace(1.0, 0.5, length, dtype=np.float32),
        "is_first": steps == 0, "is_last": steps == length - 1,
        "is_terminal": steps == length - 1,
        "language_instruction": f"pick up the bottle ({i}) — ünïcode",
        "episode_metadata": {"object": f"obj{i}", "condition": "basic", "seed": 7 * i,
                             "grid_cell": i % 25}}


def source_index(path) -> dict:
    """Split -> the indices of the written episodes it holds (the writer's index file)."""
    with open(os.path.join(path, rlds.EPISODES_FILE)) as f:
        return json.load(f)["source_index"]


def tiny_run_config(data_dir: str):
    """configs/tiny.py trained for 2 steps at batch 4 on 4 synthetic 32 px episodes (written to
    ``data_dir`` as RLDS, all train), with relative action chunks, in the 32 px simulator world
    with one object slot (the target alone): the smallest real training and evaluation runs.
    Tests that share this config share its compiled programs through the persistent cache."""
    from posa_jax.config import load_config_file
    from posa_jax.sim.defaults import sim_config
    rlds.write_episodes(make_episodes(4, length=30), data_dir, splits={"train": 1.0})
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    cfg = load_config_file(os.path.join(root, "configs", "tiny.py"))
    cfg.data.dir = data_dir
    cfg.data.prefetch = 0
    cfg.model.relative_actions = True
    cfg.sim = sim_config()
    cfg.sim.image_size, cfg.sim.num_slots = 32, 1
    cfg.train.batch_size = 4
    cfg.train.num_steps = 2
    cfg.train.log_every = 1
    cfg.optim.total_steps = 2
    cfg.optim.warmup_steps = 1
    return cfg


def load_config(name: str):
    """configs/<name>.py's config."""
    from posa_jax.config import load_config_file
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    return load_config_file(os.path.join(root, "configs", f"{name}.py"))


def xla_default_level() -> dict:
    """This process's environment without the suite's ``--xla_backend_optimization_level``
    (``tests/conftest.py``): for a subprocess that must compile at XLA's own level, the one
    users run at (bit-equality across programs; long runs that -O0 would slow)."""
    import re
    flags = re.sub(r"--xla_backend_optimization_level=\S+", "", os.environ.get("XLA_FLAGS", ""))
    return dict(os.environ, XLA_FLAGS=" ".join(flags.split()))
