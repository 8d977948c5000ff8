"""configs/cpu_grasp.py's recipe on three times the scenes: 600 demos, batch 128 for 64 epochs.

    python -m posa_jax.data.generate --config configs/gpu_grasp.py
    python -m posa_jax.train --config configs/gpu_grasp.py --workdir runs/gpu_grasp
    python -m posa_jax.evaluate --config configs/gpu_grasp.py --checkpoint runs/gpu_grasp

The model and the recipe are configs/cpu_grasp.py's (48 px, the tiny encoders, the grasp
head in the hand frame, teacher forcing, DART demos, random shifts); the data (12 demos per
grid cell and object against its 4: the CPU runs overfit their 177 scenes), the batch, the
epochs (27,282 updates: 91/100 basic on an H200, against 74/100 at 16 epochs; docs/grasp.md)
and the evaluation grow. experiments/gpu_grasp.sh runs it all; on an H100 the training at 64
epochs needs a second warm call (the script resumes it). At ffd617b and before, the file
loaded configs/quickstart.py's recipe (63/100 basic on an H100).
"""

import os

from posa_jax.config import load_config_file


def get_config():
    c = load_config_file(os.path.join(os.path.dirname(__file__), "cpu_grasp.py"))
    c.generate.objects = ("bread", "carrot")   # 2 objects x 25 cells x 12 = 600 demos
    c.generate.demos_per_cell = 12
    c.generate.batch_size = 600
    c.data.dir = "runs/gpu_grasp/data"
    c.data.name = "posa_gpu_grasp"
    c.data.decode_threads = 4
    c.train.batch_size = 128
    c.train.num_epochs = 64.0                  # 4x cpu_grasp.py: 91/100 basic against 74 at 16 (H200)
    c.train.log_every = 100
    c.train.checkpoint_every = 2000
    c.train.val_every = 2000
    c.optim.warmup_steps = 200
    c.optim.anchor_warmup_steps = 200
    c.eval.objects = c.generate.objects        # unseen_objects: its held-out set
    c.eval.conditions = "basic,unseen_background,unseen_lighting,distractors,unseen_objects"
    c.eval.trials = 50                         # per object: 100 basic episodes
    c.eval.max_batch = 512
    c.eval.videos = 0
    c.eval.expert = False
    return c
