"""The paper's configuration: CLIP ViT-B/16 text + image encoders, DINOv2 ViT-B/14 at 224 px,
two cameras, chunk 30, batch 16, AdamW 3e-4 with 2000 warm-up steps, 200k steps of which the
first 20k train the anchor loss alone, bf16 compute.

    python -m posa_jax.train --config configs/paper.py --workdir runs/paper \
        --config.pretrained.clip=/path/to/clip-vit-base-patch16 \
        --config.pretrained.dino=/path/to/dinov2-base

Without the two folders the encoders start from random weights (speed and shape checks).
"""

from posa_jax.config import base_config, text_config, vit_config


def get_config():
    c = base_config()
    m = c.model
    m.image_size = 224
    m.tokenizer = "clip"
    m.text = text_config(vocab_size=49408, context_length=77, width=512, depth=12, num_heads=8,
                         mlp_dim=2048, embed_dim=512, eos_token_id=49407)
    m.clip_vision = vit_config("clip", 224, 16, width=768, depth=12, num_heads=12, mlp_dim=3072,
                               embed_dim=512)
    # facebook/dinov2-base stores position embeddings for a 518 px (37x37) grid; the loader
    # interpolates them once to this 224 px (16x16) grid, as transformers does on every call.
    m.dino = vit_config("dinov2", 224, 14, width=768, depth=12, num_heads=12, mlp_dim=3072)
    m.anchor.dim = 512
    m.anchor.num_heads = 8
    m.flow.width = 256
    m.flow.depth = 8
    m.flow.num_heads = 4
    m.flow.dropout = 0.0
    c.train.batch_size = 16
    c.train.num_steps = 200_000
    c.train.compute_dtype = "bfloat16"
    c.optim.total_steps = 200_000
    c.optim.anchor_warmup_steps = 20_000
    return c
