"""The quickstart's recipe at its CPU scale: 200 demos, 16 epochs, 48 basic trials.

    python -m posa_jax.quickstart --config configs/cpu_grasp.py --workdir runs/cpu_grasp

About 30 minutes on the 2 cores (5 to generate, 16 to train, 3 to evaluate); the recipe and
which of its parts are the paper's: configs/quickstart.py and docs/grasp.md.
"""

import os

from posa_jax.config import load_config_file


def get_config():
    c = load_config_file(os.path.join(os.path.dirname(__file__), "quickstart.py"))
    c.generate.demos_per_cell = 4       # 200 demos
    c.generate.batch_size = 25
    c.data.dir = "runs/cpu_grasp/data"
    c.train.num_epochs = 16.0
    c.eval.trials = 24                  # per object: 48 episodes
    c.eval.max_batch = 48
    c.eval.expert = True
    return c
