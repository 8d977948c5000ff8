"""Tiny policy for CPU tests: 32 px images, one-layer encoders, a 2-block flow transformer.

    python -m posa_jax.train --config configs/tiny.py --workdir runs/tiny
"""

from posa_jax.config import base_config


def get_config():
    c = base_config()
    c.train.batch_size = 8
    c.train.num_steps = 200
    c.optim.warmup_steps = 10
    c.optim.total_steps = 200
    c.optim.anchor_warmup_steps = 0
    c.optim.lr = 1e-3
    return c
