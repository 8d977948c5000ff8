"""The embedded CPU default: the whole chain in minutes on 2 cores.

    python -m posa_jax.quickstart --config configs/quickstart.py --workdir runs/quickstart

50 demos (bread and carrot, one per grid cell) at 32 px, the tiny policy trained for 300
steps, a short closed-loop evaluation beside the scripted expert. Same code path as
configs/sim_grasp.py; only the sizes differ.
"""

import ml_collections

from posa_jax.config import base_config
from posa_jax.evaluate import eval_defaults
from posa_jax.sim.defaults import sim_config


def get_config():
    c = base_config()                # the tiny policy: 32 px, 1-layer encoders, 2 flow blocks
    c.sim = sim_config()
    c.sim.image_size = 32
    g = c.generate = ml_collections.ConfigDict()
    g.objects = ("bread", "carrot")
    g.demos_per_cell = 1
    g.first_seed = 0
    g.num_episodes = 0
    g.batch_size = 25
    g.data_dir = c.data.get_ref("dir")
    g.name = c.data.get_ref("name")
    g.overwrite = False
    c.data.dir = "runs/quickstart/data"
    c.data.block_episodes = 8
    c.model.relative_actions = True  # chunks relative to the observed state (posa_jax.actions)

    c.train.batch_size = 16
    c.train.num_steps = 300
    c.train.log_every = 25
    c.train.checkpoint_every = 100
    c.train.val_every = 100
    c.train.val_batches = 2
    c.optim.lr = 1e-3
    c.optim.warmup_steps = 30
    c.optim.total_steps = 300
    c.optim.anchor_warmup_steps = 30

    c.eval = eval_defaults()
    c.eval.conditions = "basic,unseen_lighting"
    c.eval.trials = 4
    c.eval.objects = c.generate.objects  # judge on the objects it was trained on
    c.eval.max_batch = 8
    c.eval.videos = 1
    c.eval.output = ""
    return c
