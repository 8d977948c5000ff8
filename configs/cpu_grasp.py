"""The quickstart's recipe at batch 32 for twice its epochs: 200 demos, 16 epochs, 48 basic trials.

    python -m posa_jax.quickstart --config configs/cpu_grasp.py --workdir runs/cpu_grasp

About 23 minutes on the 2 cores (3 to generate, 16 to train, 2 to evaluate). The recipe is
configs/quickstart.py's: its three changes over the quickstart of that time lifted this scale
from 21 to 26 of 48 held-out basic scenes (runs r9-r10 in docs/grasp.md): demos with DART
perturbations of the executed yaw, a grasp head that reads the turn still to make off the
images alone, and a flow trained on the demo's grasp with noise (teacher forcing) that acts on
the head's at inference. The quickstart carries them since the compile-option change that made
its training steps cheaper (docs/grasp.md).
"""

import os

from posa_jax.config import load_config_file


def get_config():
    c = load_config_file(os.path.join(os.path.dirname(__file__), "quickstart.py"))
    c.generate.batch_size = 25
    c.data.dir = "runs/cpu_grasp/data"
    c.train.batch_size = 32
    c.train.num_epochs = 16.0
    c.train.checkpoint_every = 500
    c.train.val_every = 500
    c.eval.trials = 24                  # per object: 48 episodes
    c.eval.max_batch = 48
    c.eval.expert = True
    return c
