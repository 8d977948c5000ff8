"""The long-horizon / spatial tasks on one GPU: the sim_grasp model trained on one task's
demos (``generate.task``), judged stage by stage on the held-out instruction combos.

    python -m posa_jax.data.generate --config configs/sim_tasks.py
    python -m posa_jax.train --config configs/sim_tasks.py --workdir runs/place_side
    python -m posa_jax.evaluate --config configs/sim_tasks.py --checkpoint runs/place_side \
        --tasks place_side --trials 100

Another task: ``--config.generate.task=box_long --config.data.name=posa_sim_box_long``.
"""

import importlib.util
import os


def _sim_grasp():
    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "sim_grasp.py")
    spec = importlib.util.spec_from_file_location("posa_sim_grasp_config", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def get_config():
    c = _sim_grasp().get_config()
    c.generate.task = "place_side"
    c.generate.num_episodes = 600
    c.data.name = "posa_sim_place_side"
    return c
