"""Parity of our CLIP / DINOv2 modules with the recorded PyTorch transformers outputs.

The fixtures (tests/fixtures/hf/, built by experiments/make_parity_fixtures.py) are tiny random
checkpoints saved by transformers with safetensors, plus their outputs on fixed inputs.
"""

import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from posa_jax import weights

HERE = os.path.dirname(__file__)
CLIP = os.path.join(HERE, "fixtures", "hf", "clip_tiny")
DINO = os.path.join(HERE, "fixtures", "hf", "dinov2_tiny")
TOL = 1e-4


def max_err(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a, np.float32) - np.asarray(b, np.float32))))


@pytest.fixture(scope="module")
def clip():
    return weights.load_clip(CLIP), dict(np.load(os.path.join(CLIP, "parity.npz")))


@pytest.fixture(scope="module")
def dino():
    return weights.load_dinov2(DINO), dict(np.load(os.path.join(DINO, "parity.npz")))


def copy_folder(src, tmp_path, name="model"):
    dst = tmp_path / name
    shutil.copytree(src, dst)
    return dst


def edit_config(folder, fn):
    path = folder / "config.json"
    cfg = json.loads(path.read_text())
    fn(cfg)
    path.write_text(json.dumps(cfg))


# ------------------------------------------------------------------------- parity


def test_clip_text_parity(clip):
    w, ref = clip
    out = w.text.build().apply(w.text.variables, jnp.asarray(ref["token_ids"]))
    for ours, theirs in [("tokens", "text_tokens"), ("pooled", "text_pooled"),
                         ("embed", "text_embed")]:
        assert out[ours].shape == ref[theirs].shape
        assert max_err(out[ours], ref[theirs]) < TOL, ours


@pytest.mark.parametrize("size", ["32x32", "48x40", "48x48"])
def test_clip_vision_parity(clip, size):
    """Native size, then run-time position interpolation (non-square and square)."""
    w, ref = clip
    out = w.vision.build().apply(w.vision.variables, jnp.asarray(ref[f"images_{size}"]))
    h, wd = map(int, size.split("x"))
    assert out["grid"] == (h // 8, wd // 8)
    for key in ("patch_tokens", "cls", "embed"):
        assert out[key].shape == ref[f"{key}_{size}"].shape
        assert max_err(out[key], ref[f"{key}_{size}"]) < TOL, key


def test_clip_loaded_at_other_image_size(clip):
    """image_size=48 resizes the table at load time; equals transformers' run-time resize."""
    ref = clip[1]
    w48 = weights.load_clip(CLIP, image_size=48)
    assert w48.vision.variables["params"]["pos_embedding"].shape == (1 + 36, 40)
    out = w48.vision.build().apply(w48.vision.variables, jnp.asarray(ref["images_48x48"]))
    for key in ("patch_tokens", "cls", "embed"):
        assert max_err(out[key], ref[f"{key}_48x48"]) < TOL, key


@pytest.mark.parametrize("size", ["28x28", "42x35", "21x21"])
def test_dinov2_parity(dino, size):
    """Native size, interpolation up (non-square) and down."""
    w, ref = dino
    out = w.build().apply(w.variables, jnp.asarray(ref[f"images_{size}"]))
    for key in ("patch_tokens", "cls"):
        assert out[key].shape == ref[f"{key}_{size}"].shape
        assert max_err(out[key], ref[f"{key}_{size}"]) < TOL, key
    assert "embed" not in out


def test_dinov2_loaded_at_other_image_size(dino):
    ref = dino[1]
    w = weights.load_dinov2(DINO, image_size=21)
    assert w.kwargs["image_size"] == 21
    out = w.build().apply(w.variables, jnp.asarray(ref["images_21x21"]))
    assert max_err(out["patch_tokens"], ref["patch_tokens_21x21"]) < TOL


def test_trees_match_module_init(clip, dino):
    w = clip[0]
    key = jax.random.PRNGKey(0)
    image = jnp.zeros((1, 32, 32, 3), jnp.float32)
    cases = [(w.vision, image), (w.text, jnp.zeros((1, 77), jnp.int32)),
             (dino[0], jnp.zeros((1, 28, 28, 3), jnp.float32))]
    for loaded, x in cases:
        init = jax.eval_shape(loaded.build().init, key, x)  # init's tree, no compute
        assert jax.tree.structure(loaded.variables) == jax.tree.structure(init)
        shapes = jax.tree.map(lambda a: a.shape, init)
        assert jax.tree.map(lambda a: a.shape, loaded.variables) == shapes
        assert all(a.dtype == np.float32 for a in jax.tree.leaves(loaded.variables))


def test_dinov2_accepts_transformers5_names(tmp_path, dino):
    """The same tensors under transformers 5's in-memory names load to the same params."""
    folder = copy_folder(DINO, tmp_path)
    tensors = load_file(str(folder / "model.safetensors"))
    renamed = {k.replace("attention.attention.query", "attention.q_proj")
               .replace("attention.output.dense", "attention.o_proj"): v
               for k, v in tensors.items()}
    assert renamed.keys() != tensors.keys()
    save_file(renamed, str(folder / "model.safetensors"))
    loaded = weights.load_dinov2(str(folder))
    same = jax.tree.map(np.array_equal, loaded.variables, dino[0].variables)
    assert all(jax.tree.leaves(same))


# ------------------------------------------------------------------------- tokenizer


def test_tokenizer_ids_identical(clip):
    w, ref = clip
    tok = weights.load_clip_tokenizer(CLIP, context_length=77)
    ids = tok(list(ref["texts"]))
    assert ids.dtype == np.int32 and ids.shape == (20, 77)
    np.testing.assert_array_equal(ids, ref["token_ids"])
    assert tok.vocab_size == w.text.kwargs["vocab_size"]
    assert tok.eos_token_id == w.text.kwargs["eos_token_id"]  # legacy eos_token_id == 2 config
    assert (ids[:, 0] == tok.sot_token_id).all()


def test_tokenizer_from_vocab_and_merges_only(tmp_path, clip):
    folder = tmp_path / "tok"
    folder.mkdir()
    for name in ("vocab.json", "merges.txt"):
        shutil.copy(os.path.join(CLIP, name), folder / name)
    tok = weights.load_clip_tokenizer(str(folder))
    np.testing.assert_array_equal(tok(list(clip[1]["texts"])), clip[1]["token_ids"])


def test_tokenizer_too_long_and_missing_files(tmp_path):
    tok = weights.load_clip_tokenizer(CLIP, context_length=8)
    with pytest.raises(ValueError, match="context_length"):
        tok("pick up the red bottle on the left and put it in the box")
    assert tok("grasp").shape == (1, 8)
    with pytest.raises(ValueError, match="vocab.json"):
        weights.load_clip_tokenizer(str(tmp_path))


def test_non_legacy_eos_id_is_used(tmp_path):
    folder = copy_folder(CLIP, tmp_path)
    edit_config(folder, lambda c: c["text_config"].update(eos_token_id=7))
    assert weights.load_clip(str(folder)).text.kwargs["eos_token_id"] == 7


# ------------------------------------------------------------------------- bad folders


def test_wrong_model_type(tmp_path):
    folder = tmp_path / "bert"
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps({"model_type": "bert"}))
    with pytest.raises(ValueError, match=r"config\.json.*'bert'"):
        weights.load_clip(str(folder))
    with pytest.raises(ValueError, match=r"config\.json.*'clip'"):
        weights.load_dinov2(CLIP)


def test_pickle_only_folder_refused(tmp_path):
    folder = tmp_path / "pt"
    folder.mkdir()
    shutil.copy(os.path.join(DINO, "config.json"), folder / "config.json")
    (folder / "pytorch_model.bin").write_bytes(b"not to be unpickled")
    with pytest.raises(ValueError, match=r"pytorch_model\.bin.*safetensors.*save_pretrained"):
        weights.load_dinov2(str(folder))


def test_hidden_size_mismatch_names_keys(tmp_path):
    folder = copy_folder(CLIP, tmp_path)
    edit_config(folder, lambda c: c["vision_config"].update(hidden_size=48))
    with pytest.raises(ValueError) as err:
        weights.load_clip(str(folder))
    msg = str(err.value)
    assert "model.safetensors" in msg
    assert "vision_model.encoder.layers.0.self_attn.q_proj.weight" in msg
    assert "vision_model.post_layernorm.weight" in msg
    assert "text_model" not in msg  # the text tower still matches


def test_missing_and_unexpected_keys(tmp_path):
    folder = copy_folder(DINO, tmp_path)
    tensors = load_file(str(folder / "model.safetensors"))
    del tensors["encoder.layer.1.mlp.fc2.bias"]
    tensors["encoder.layer.2.norm1.weight"] = np.ones(48, np.float32)
    save_file(tensors, str(folder / "model.safetensors"))
    with pytest.raises(ValueError) as err:
        weights.load_dinov2(str(folder))
    msg = str(err.value)
    assert "missing encoder.layer.1.mlp.fc2.bias" in msg
    assert "unexpected encoder.layer.2.norm1.weight" in msg
