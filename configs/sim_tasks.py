"""The long-horizon / spatial tasks on one GPU: the sim_grasp model trained on one task's
demos (``generate.task``), judged stage by stage on the held-out instruction combos.

    python -m posa_jax.data.generate --config configs/sim_tasks.py
    python -m posa_jax.train --config configs/sim_tasks.py --workdir runs/place_side
    python -m posa_jax.evaluate --config configs/sim_tasks.py --checkpoint runs/place_side \
        --tasks place_side --trials 100

Another task: ``--config.generate.task=box_long --config.data.name=posa_sim_box_long``.
"""

import os

from posa_jax.config import load_config_file


def get_config():
    c = load_config_file(os.path.join(os.path.dirname(os.path.abspath(__file__)), "sim_grasp.py"))
    c.generate.task = "place_side"
    c.generate.num_episodes = 600
    c.data.name = "posa_sim_place_side"
    return c
