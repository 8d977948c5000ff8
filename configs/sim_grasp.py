"""The simulated grasp task on one GPU: 96 px cameras, small random-init ViTs, the paper's
flow transformer (8 layers, 4 heads, width 256), 1200 demos (6 objects x 25 cells x 8).

    python -m posa_jax.data.generate --config configs/sim_grasp.py
    python -m posa_jax.train --config configs/sim_grasp.py --workdir runs/grasp
    python -m posa_jax.evaluate --config configs/sim_grasp.py --checkpoint runs/grasp
"""

from posa_jax.config import base_config, eval_defaults, generate_defaults, text_config, vit_config
from posa_jax.sim import objects
from posa_jax.sim.defaults import sim_config


def get_config():
    c = base_config()
    c.sim = sim_config()
    c.sim.image_size = 96
    c.sim.num_slots = 7            # the "distractors" condition places 6 distractors
    c.generate = generate_defaults(c.data)   # the whole protocol
    c.generate.objects = objects.TRAIN_NAMES
    c.data.dir = "data_dir"

    m = c.model
    m.image_size = 96
    m.relative_actions = True       # chunks relative to the observed state
    # heads of 64, as in the paper's ViT-B encoders: cuDNN's flash attention at head dim 32 ran
    # the loop 8% slower at batch 512, and the CPU check trained no worse
    # (experiments/results/gpu/call_h200_adc8847, experiments/results/heads_cpu_adc8847.json)
    m.text = text_config(258, 77, width=128, depth=2, num_heads=2, mlp_dim=512, embed_dim=128,
                         eos_token_id=257)
    # CLIP-like patch 8 -> a 12x12 anchor grid (the paper's sigmas then cover several patches);
    # DINOv2-like patch 12 -> 8x8 refined tokens per camera.
    m.clip_vision = vit_config("clip", 96, 8, width=128, depth=4, num_heads=2, mlp_dim=512,
                               embed_dim=128)
    m.dino = vit_config("dinov2", 96, 12, width=128, depth=4, num_heads=2, mlp_dim=512)
    # cuDNN's fused attention in the two ViTs on a GPU (XLA's elsewhere): the loop at batch
    # 512 ran at 13,466 samples/s with it on an H100 (experiments/results/gpu/step_h100_6e74ab6)
    m.clip_vision.attention_impl = m.dino.attention_impl = "auto"
    m.anchor.dim = 128
    m.anchor.num_heads = 4
    m.flow.width = 256
    m.flow.depth = 8
    m.flow.num_heads = 4
    # the recipe that grasps on the CPU (configs/quickstart.py, docs/grasp.md)
    m.action_mode = "ee"
    m.keypoints = True
    m.keypoints_3d = True
    m.position_code = True
    m.flow.adaln = True
    c.loss.keypoint_weight = 1.0
    c.train.ema_decay = 0.999
    c.data.block_episodes = 64
    c.data.decode_threads = 4

    c.train.batch_size = 64
    # lr, warm-ups and EMA decay are stated for batch 64: --config.train.batch_size=256 keeps
    # them in samples (lr x4, warm-ups / 4, decay ^ 4; posa_jax.train.scale_to_batch)
    c.optim.reference_batch = 64
    c.train.num_steps = 20_000
    c.train.compute_dtype = "bfloat16"
    c.train.log_every = 100
    c.train.checkpoint_every = 1000
    c.train.val_every = 1000
    c.optim.warmup_steps = 500
    c.optim.total_steps = 20_000
    c.optim.anchor_warmup_steps = 2000  # the paper's 10% anchor-only stage

    c.eval = eval_defaults()
    return c
