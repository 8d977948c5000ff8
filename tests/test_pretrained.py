"""Pretrained CLIP / DINOv2 folders (the committed tiny fixtures) into a full policy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from posa_jax import weights
from posa_jax.config import text_config, validate_config, vit_config
from posa_jax.models import policy as P
from posa_jax.pretrained import load_pretrained_into
from posa_jax.tokenizer import make_tokenizer
from tests.synthetic import load_config

CLIP = "tests/fixtures/hf/clip_tiny"
DINO = "tests/fixtures/hf/dinov2_tiny"


def fixture_config():
    c = load_config("tiny")
    c.model.image_size = 56
    c.model.tokenizer = "clip"
    c.model.text = text_config(617, 77, 32, 2, 4, 48, 24, eos_token_id=616)
    c.model.clip_vision = vit_config("clip", 56, 8, 40, 2, 4, 56, embed_dim=24)
    c.model.dino = vit_config("dinov2", 56, 7, 48, 2, 4, 96)
    c.pretrained.clip, c.pretrained.dino = CLIP, DINO
    return c


def test_pretrained_subtrees_replace_random_ones():
    c = fixture_config()
    validate_config(c)
    tok = make_tokenizer(c)
    model = P.build_policy(c, tok(c.model.end_query)[0])
    params = P.init_params(model, jax.random.key(0))
    loaded = load_pretrained_into(params, c)
    ref = weights.load_clip(CLIP, image_size=56)
    for a, b in zip(jax.tree.leaves(loaded["text"]), jax.tree.leaves(ref.text.variables)):
        np.testing.assert_array_equal(a, b)
    dino = weights.load_dinov2(DINO, image_size=56)
    for a, b in zip(jax.tree.leaves(loaded["dino"]), jax.tree.leaves(dino.variables)):
        np.testing.assert_array_equal(a, b)
    # the policy's own text embedding equals the standalone tower's on the same tokens
    ids = jnp.asarray(tok(["pick up the bread"]))
    ours = model.apply({"params": loaded}, jnp.zeros((1, 2, 56, 56, 3), jnp.uint8), ids,
                       method=P.PosAPolicy.encode)["f_x"]
    alone = ref.text.build().apply(ref.text.variables, ids)["embed"]
    np.testing.assert_allclose(ours, alone, atol=1e-5)


def test_architecture_mismatch_lists_the_keys():
    c = fixture_config()
    c.model.clip_vision.width = 64
    c.model.text.depth = 3
    tok = make_tokenizer(c)
    model = P.build_policy(c, tok(c.model.end_query)[0])
    params = jax.eval_shape(lambda r: P.init_params(model, r), jax.random.key(0))
    with pytest.raises(ValueError) as err:
        load_pretrained_into(params, c)
    msg = str(err.value)
    assert "clip_vision.width=64" in msg and "has 40" in msg and "text.depth=3" in msg
