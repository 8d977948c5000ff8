"""The quickstart's recipe at its CPU scale: 200 demos, 16 epochs, 48 basic trials.

    python -m posa_jax.quickstart --config configs/cpu_grasp.py --workdir runs/cpu_grasp

About 23 minutes on the 2 cores (4 to generate, 16 to train, 2 to evaluate). The recipe is
configs/quickstart.py's plus three changes that lifted this scale from 21 to 26 of 48 held-out
basic scenes (runs r9-r10 in docs/grasp.md): demos with DART perturbations of the executed
yaw, a grasp head that reads the turn still to make off the images alone, and a flow trained
on the demo's grasp with noise (teacher forcing) that acts on the head's at inference. On the
quickstart's 100 demos and 8 epochs the same changes scored 0 of 24 (the head is too rough
there, and the flow trusts it), so the quickstart keeps its own.
"""

import os

from posa_jax.config import load_config_file


def get_config():
    c = load_config_file(os.path.join(os.path.dirname(__file__), "quickstart.py"))
    c.generate.demos_per_cell = 4       # 200 demos
    c.generate.yaw_noise = 0.35         # DART: the executed yaw wanders, the labels stay clean
    m = c.model
    m.grasp_frame = "hand"              # the head reads the turn off the images alone
    m.grasp_teacher = True              # the flow trains on the demo's grasp with noise of about
    m.grasp_noise_m = 0.02              # the head's held-out error; it acts on the head's
    m.grasp_noise_rad = 0.09
    c.generate.batch_size = 25
    c.data.dir = "runs/cpu_grasp/data"
    c.train.num_epochs = 16.0
    c.eval.trials = 24                  # per object: 48 episodes
    c.eval.max_batch = 48
    c.eval.expert = True
    return c
