"""The embedded CPU default: the whole chain in under 10 minutes on 2 cores, a policy that grasps.

    python -m posa_jax.quickstart --config configs/quickstart.py --workdir runs/quickstart

200 demos (bread and carrot, four per grid cell, with DART perturbations of the executed yaw)
at 48 px, the tiny encoders with an 8x8 anchor grid, 6 epochs at batch 8, a closed-loop
evaluation on 24 held-out seeds. The recipe (docs/grasp.md says which parts are the paper's and
which are ours): keypoint tokens read off the anchor maps and lifted to the table with the
camera geometry, a keypoint loss that sharpens the maps, a grasp head that reads the turn still
to make off the images and feeds the flow (trained on the demo's grasp with noise, acting on
the head's), random shifts of the images with the intrinsics moved along, a position code on
the refined tokens, adaLN-Zero conditioning of the flow, end-effector actions normalised per
chunk step and executed through IK, EMA weights, a full shuffle, a schedule in epochs.
configs/cpu_grasp.py is the same recipe at batch 32 for 16 epochs.
"""

from posa_jax.config import base_config, eval_defaults, generate_defaults, vit_config
from posa_jax.sim.defaults import sim_config


def get_config():
    c = base_config()                # the tiny policy: 1-layer encoders, 2 flow blocks
    size = 48
    c.sim = sim_config()
    c.sim.image_size = size
    g = c.generate = generate_defaults(c.data)
    g.objects = ("bread", "carrot")
    g.demos_per_cell = 4             # 200 demos
    g.batch_size = 50
    g.yaw_noise = 0.35               # DART: the executed yaw wanders, the labels stay clean
    c.data.dir = "runs/quickstart/data"
    c.data.block_episodes = 0        # a full shuffle (the whole split stays decoded)

    m = c.model
    m.image_size = size
    # CLIP patch 6 -> an 8x8 anchor grid; DINOv2 patch 12 -> 4x4 refined tokens per camera
    m.clip_vision = vit_config("clip", size, 6, width=32, depth=1, num_heads=2, mlp_dim=64,
                               embed_dim=32)
    m.dino = vit_config("dinov2", size, 12, width=32, depth=1, num_heads=2, mlp_dim=64)
    m.action_mode = "ee"             # TCP position + yaw + gripper, per-step stats, via IK
    m.keypoints = True               # soft-argmax tokens of the anchor maps ...
    m.keypoints_3d = True            # ... with their rays' points on the table
    m.position_code = True
    m.flow.width = 64
    m.flow.adaln = True              # tau and the non-visual tokens modulate every block
    c.loss.keypoint_weight = 1.0     # the maps' soft-argmax pulled onto the projected points
    m.grasp_head = True              # the target's grasp point and yaw still to turn, read off
    #                                  the features under the task map, as a token for the flow
    m.grasp_frame = "hand"           # ... the turn read off the images alone
    m.grasp_teacher = True           # the flow trains on the demo's grasp with noise of about
    m.grasp_noise_m = 0.02           # the head's held-out error; it acts on the head's
    m.grasp_noise_rad = 0.09
    c.train.shift_pixels = 3         # random shifts of both cameras, the intrinsics moved along

    c.train.batch_size = 8           # on 2 cores the updates, more than the samples, set the score
    c.train.num_epochs = 6.0         # sets num_steps and the cosine horizon
    c.train.ema_decay = 0.999
    c.train.log_every = 50
    c.train.checkpoint_every = 1000
    c.train.val_every = 1000
    c.train.val_batches = 2
    c.optim.lr = 1e-3
    c.optim.warmup_steps = 100
    c.optim.anchor_warmup_steps = 200

    c.eval = eval_defaults()
    c.eval.conditions = "basic"
    c.eval.trials = 12               # per object: 24 episodes on held-out seeds
    c.eval.objects = c.generate.objects  # judge on the objects it was trained on
    c.eval.max_batch = 24
    c.eval.videos = 1
    c.eval.output = ""
    c.eval.expert = False            # True: the scripted expert beside it (a harness check)
    return c
