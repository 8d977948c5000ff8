"""Hugging Face folders (config.json + safetensors, tokenizer files) -> our Flax modules.

API:
- ``load_clip(folder, image_size=None) -> ClipWeights`` with ``.vision`` and ``.text``
  (``LoadedModule``) and ``.logit_scale`` (float, CLIP's learned log temperature).
- ``load_dinov2(folder, image_size=None) -> LoadedModule``.
- ``LoadedModule``: ``kwargs`` (plain python constructor arguments, e.g. for a config),
  ``variables`` (``{'params': ...}``, exactly the structure ``module.init`` returns, float32
  numpy leaves) and ``build(**overrides)`` -> ``ViT`` / ``TextEncoder`` (e.g. ``dtype=``,
  ``attention_impl=``). So ``w.vision.build().apply(w.vision.variables, images)``.
- ``load_clip_tokenizer(folder, context_length=77) -> ClipTokenizer``, same contract as
  ``posa_jax.tokenizer.ByteTokenizer``.

Rules: configs are read with transformers' ``CLIPConfig`` / ``Dinov2Config`` (no torch needed);
weights only from safetensors (pickled ``.bin`` checkpoints are refused, never opened); any
missing, unexpected or mis-shaped tensor raises one ``ValueError`` listing them all with the
file name. ``image_size`` other than the checkpoint's resizes the position-embedding table once
at load time with the same bicubic rule the modules use at run time (``vit.resize_pos_embedding``),
so a module loaded at 96 px gives what transformers gives at 96 px with
``interpolate_pos_encoding=True``. DINOv2 tensors are accepted under both the hub's names
(``attention.attention.query``) and transformers 5's (``attention.q_proj``).
Legacy CLIP configs (``text_config.eos_token_id == 2``, the OpenAI checkpoints) pool at the
argmax of the ids in transformers; we set ``eos_token_id = vocab_size - 1`` (the
``<|endoftext|>`` id of CLIP's vocabulary), which selects the same position.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from posa_jax.models.text import TextEncoder
from posa_jax.models.vit import ViT, resize_pos_embedding

_CONVERT_HINT = (
    "safetensors weights are required (pickled checkpoints are never loaded). Convert once "
    "where torch is installed: python -c \"from transformers import AutoModel; "
    "AutoModel.from_pretrained('FOLDER').save_pretrained('FOLDER', safe_serialization=True)\"")

# Tensors a checkpoint may carry that our modules do not use.
_IGNORED = re.compile(r"(^|\.)position_ids$|^logit_scale$|^embeddings\.mask_token$")

# transformers 5 DINOv2 names -> hub (legacy) names.
_DINOV2_RENAMES = [("attention.q_proj", "attention.attention.query"),
                   ("attention.k_proj", "attention.attention.key"),
                   ("attention.v_proj", "attention.attention.value"),
                   ("attention.o_proj", "attention.output.dense")]


@dataclasses.dataclass(frozen=True)
class LoadedModule:
    """Constructor kwargs + variables ``{'params': ...}`` of one of our modules."""

    module: str  # 'ViT' | 'TextEncoder'
    kwargs: dict[str, Any]
    variables: dict[str, Any]

    def build(self, **overrides: Any):
        cls = {"ViT": ViT, "TextEncoder": TextEncoder}[self.module]
        return cls(**{**self.kwargs, **overrides})


@dataclasses.dataclass(frozen=True)
class ClipWeights:
    vision: LoadedModule
    text: LoadedModule
    logit_scale: float


# ----------------------------------------------------------------------------- files


def read_config(folder: str, model_types: Sequence[str]) -> dict[str, Any]:
    """config.json of ``folder`` as a dict; ValueError if absent or of another model_type."""
    path = os.path.join(folder, "config.json")
    if not os.path.isfile(path):
        raise ValueError(f"{path} not found: expected a Hugging Face model folder")
    with open(path) as f:
        raw = json.load(f)
    if raw.get("model_type") not in model_types:
        raise ValueError(f"{path} has model_type {raw.get('model_type')!r}; expected one of "
                         f"{list(model_types)}")
    return raw


def read_safetensors(folder: str) -> tuple[dict[str, np.ndarray], str]:
    """All tensors of the folder's safetensors file(s) -> ({name: float32 array}, file names)."""
    from safetensors import safe_open

    index = os.path.join(folder, "model.safetensors.index.json")
    if os.path.isfile(index):
        with open(index) as f:
            files = sorted(set(json.load(f)["weight_map"].values()))
    else:
        files = sorted(f for f in os.listdir(folder) if f.endswith(".safetensors"))
    if not files:
        pickled = [f for f in os.listdir(folder) if f.endswith((".bin", ".pt", ".pth", ".ckpt"))]
        what = f"only pickled weights {pickled}" if pickled else "no weight files"
        raise ValueError(f"{folder} has {what}; {_CONVERT_HINT.replace('FOLDER', folder)}")
    tensors = {}
    for name in files:
        with safe_open(os.path.join(folder, name), framework="np") as f:
            for key in f.keys():
                tensors[key] = np.asarray(f.get_tensor(key)).astype(np.float32)
    return tensors, ", ".join(os.path.join(folder, n) for n in files)


# ----------------------------------------------------------------------------- conversion

Spec = dict[tuple[str, ...], tuple[str, Callable[[np.ndarray, tuple], np.ndarray]]]


def _dense(x, shape):  # torch Linear [out, in] -> flax kernel [in, out]
    return x.T


def _conv(x, shape):  # torch Conv2d [out, in, kh, kw] -> flax [kh, kw, in, out]
    return x.transpose(2, 3, 1, 0)


def _same(x, shape):
    return x


def _squeeze(x, shape):  # DINOv2 stores cls as [1, 1, D]
    return x.reshape(shape) if x.size == int(np.prod(shape)) else x


def _positions(x, shape):
    """Position table [(1,) 1 + g*g, D] -> [1 + g'*g', D] of the expected shape (bicubic)."""
    x = x.reshape(x.shape[-2:])
    n_src, n_dst = x.shape[0] - 1, shape[0] - 1
    g_src, g_dst = int(round(n_src ** 0.5)), int(round(n_dst ** 0.5))
    if n_src == n_dst or g_src * g_src != n_src or g_dst * g_dst != n_dst or x.shape[1] != shape[1]:
        return x  # same grid, or not resizable: the shape check reports it
    patch = resize_pos_embedding(jnp.asarray(x[1:]), (g_src, g_src), (g_dst, g_dst))
    return np.concatenate([x[:1], np.asarray(patch)], axis=0)


def _linear(spec: Spec, ours: tuple[str, ...], theirs: str, bias: bool = True) -> None:
    spec[ours + ("kernel",)] = (theirs + ".weight", _dense)
    if bias:
        spec[ours + ("bias",)] = (theirs + ".bias", _same)


def _norm(spec: Spec, ours: tuple[str, ...], theirs: str) -> None:
    spec[ours + ("scale",)] = (theirs + ".weight", _same)
    spec[ours + ("bias",)] = (theirs + ".bias", _same)


def _clip_block(spec: Spec, i: int, pre: str) -> None:
    b, t = ("params", f"block_{i}"), f"{pre}encoder.layers.{i}."
    for ours, theirs in [("q", "q_proj"), ("k", "k_proj"), ("v", "v_proj"), ("out", "out_proj")]:
        _linear(spec, b + ("attn", ours), t + "self_attn." + theirs)
    _norm(spec, b + ("norm1",), t + "layer_norm1")
    _norm(spec, b + ("norm2",), t + "layer_norm2")
    _linear(spec, b + ("fc1",), t + "mlp.fc1")
    _linear(spec, b + ("fc2",), t + "mlp.fc2")


def clip_vision_spec(depth: int) -> Spec:
    """Our ViT(style='clip') param paths -> (CLIPModel tensor name, converter)."""
    p, pre = ("params",), "vision_model."
    spec: Spec = {
        p + ("patch_embed", "kernel"): (pre + "embeddings.patch_embedding.weight", _conv),
        p + ("cls",): (pre + "embeddings.class_embedding", _same),
        p + ("pos_embedding",): (pre + "embeddings.position_embedding.weight", _positions),
    }
    _norm(spec, p + ("pre_norm",), pre + "pre_layrnorm")
    for i in range(depth):
        _clip_block(spec, i, pre)
    _norm(spec, p + ("final_norm",), pre + "post_layernorm")
    _linear(spec, p + ("proj",), "visual_projection", bias=False)
    return spec


def clip_text_spec(depth: int) -> Spec:
    """Our TextEncoder param paths -> (CLIPModel tensor name, converter)."""
    p, pre = ("params",), "text_model."
    spec: Spec = {
        p + ("token_embedding", "embedding"): (pre + "embeddings.token_embedding.weight", _same),
        p + ("pos_embedding",): (pre + "embeddings.position_embedding.weight", _same),
    }
    for i in range(depth):
        _clip_block(spec, i, pre)
    _norm(spec, p + ("final_norm",), pre + "final_layer_norm")
    _linear(spec, p + ("proj",), "text_projection", bias=False)
    return spec


def dinov2_spec(depth: int) -> Spec:
    """Our ViT(style='dinov2') param paths -> (Dinov2Model hub tensor name, converter)."""
    p = ("params",)
    spec: Spec = {
        p + ("patch_embed", "kernel"): ("embeddings.patch_embeddings.projection.weight", _conv),
        p + ("patch_embed", "bias"): ("embeddings.patch_embeddings.projection.bias", _same),
        p + ("cls",): ("embeddings.cls_token", _squeeze),
        p + ("pos_embedding",): ("embeddings.position_embeddings", _positions),
    }
    for i in range(depth):
        b, t = p + (f"block_{i}",), f"encoder.layer.{i}."
        for ours, theirs in [("q", "attention.attention.query"), ("k", "attention.attention.key"),
                             ("v", "attention.attention.value"), ("out", "attention.output.dense")]:
            _linear(spec, b + ("attn", ours), t + theirs)
        _norm(spec, b + ("norm1",), t + "norm1")
        _norm(spec, b + ("norm2",), t + "norm2")
        _linear(spec, b + ("fc1",), t + "mlp.fc1")
        _linear(spec, b + ("fc2",), t + "mlp.fc2")
        spec[b + ("ls1", "scale")] = (t + "layer_scale1.lambda1", _same)
        spec[b + ("ls2", "scale")] = (t + "layer_scale2.lambda1", _same)
    _norm(spec, p + ("final_norm",), "layernorm")
    return spec


def expected_shapes(module, example: jax.ShapeDtypeStruct) -> dict[tuple[str, ...], tuple]:
    """Flat {param path: shape} of ``module.init`` on an input like ``example`` (no compute)."""
    tree = jax.eval_shape(module.init, jax.random.PRNGKey(0), example)
    return {k: tuple(v.shape) for k, v in traverse_util.flatten_dict(tree).items()}


def convert(spec: Spec, tensors: dict[str, np.ndarray], shapes: dict[tuple, tuple],
            problems: list[str]) -> dict[str, Any]:
    """Fill the variables of ``shapes`` from ``tensors`` by ``spec``; append problems found."""
    if set(spec) != set(shapes):
        raise AssertionError(f"spec/module mismatch: {sorted(set(spec) ^ set(shapes))}")
    flat = {}
    for path, (name, fn) in spec.items():
        if name not in tensors:
            problems.append(f"missing {name}")
            continue
        value = fn(tensors[name], shapes[path])
        if tuple(value.shape) != shapes[path]:
            problems.append(f"shape of {name}: file {list(tensors[name].shape)}, expected "
                            f"{list(shapes[path])} for {'/'.join(path[1:])}")
            continue
        flat[path] = np.ascontiguousarray(value, np.float32)
    return traverse_util.unflatten_dict(flat)


def check_unused(tensors: dict[str, np.ndarray], specs: Sequence[Spec], problems: list[str],
                 source: str) -> None:
    """Report tensors no spec reads (except known unused ones); raise if any problem."""
    used = {name for spec in specs for name, _ in spec.values()}
    problems += [f"unexpected {k}" for k in sorted(tensors) if k not in used
                 and not _IGNORED.search(k)]
    if problems:
        raise ValueError(f"{source} does not match the model described by config.json:\n  "
                         + "\n  ".join(problems))


# ----------------------------------------------------------------------------- loaders


def _image_example(image_size: int) -> jax.ShapeDtypeStruct:
    return jax.ShapeDtypeStruct((1, image_size, image_size, 3), jnp.float32)


def _int_size(value: Any, what: str) -> int:
    if isinstance(value, (list, tuple)):
        if len(set(value)) != 1:
            raise ValueError(f"{what} must be square, got {value}")
        value = value[0]
    return int(value)


def load_clip(folder: str, image_size: int | None = None) -> ClipWeights:
    """CLIPModel folder -> ClipWeights (vision ViT at ``image_size`` or the checkpoint's size)."""
    from transformers import CLIPConfig

    raw = read_config(folder, ["clip"])
    cfg = CLIPConfig.from_dict(raw)
    v, t = cfg.vision_config, cfg.text_config
    patch = _int_size(v.patch_size, "vision_config.patch_size")
    vision_kwargs = dict(
        style="clip", image_size=int(image_size or _int_size(v.image_size, "image_size")),
        patch_size=patch, width=v.hidden_size, depth=v.num_hidden_layers,
        num_heads=v.num_attention_heads, mlp_dim=v.intermediate_size,
        embed_dim=cfg.projection_dim, layer_norm_eps=float(v.layer_norm_eps),
        mlp_act=v.hidden_act)
    eos = t.eos_token_id[0] if isinstance(t.eos_token_id, (list, tuple)) else t.eos_token_id
    text_kwargs = dict(
        vocab_size=t.vocab_size, context_length=t.max_position_embeddings, width=t.hidden_size,
        depth=t.num_hidden_layers, num_heads=t.num_attention_heads, mlp_dim=t.intermediate_size,
        embed_dim=cfg.projection_dim, eos_token_id=t.vocab_size - 1 if eos == 2 else int(eos),
        layer_norm_eps=float(t.layer_norm_eps), mlp_act=t.hidden_act)
    if vision_kwargs["image_size"] % patch:
        raise ValueError(f"image_size {vision_kwargs['image_size']} is not a multiple of the "
                         f"checkpoint's patch_size {patch}")

    tensors, source = read_safetensors(folder)
    vision, text = ViT(**vision_kwargs), TextEncoder(**text_kwargs)
    vspec, tspec = clip_vision_spec(v.num_hidden_layers), clip_text_spec(t.num_hidden_layers)
    problems: list[str] = []
    vvars = convert(vspec, tensors, expected_shapes(vision, _image_example(vision.image_size)),
                    problems)
    ids = jax.ShapeDtypeStruct((1, text.context_length), jnp.int32)
    tvars = convert(tspec, tensors, expected_shapes(text, ids), problems)
    check_unused(tensors, [vspec, tspec], problems, source)
    scale = float(tensors["logit_scale"]) if "logit_scale" in tensors else float("nan")
    return ClipWeights(LoadedModule("ViT", vision_kwargs, vvars),
                       LoadedModule("TextEncoder", text_kwargs, tvars), scale)


def load_dinov2(folder: str, image_size: int | None = None) -> LoadedModule:
    """Dinov2Model folder -> LoadedModule of ViT(style='dinov2') at ``image_size``."""
    from transformers import Dinov2Config

    raw = read_config(folder, ["dinov2"])
    cfg = Dinov2Config.from_dict(raw)
    cfg_file = os.path.join(folder, "config.json")
    if cfg.use_swiglu_ffn or not cfg.qkv_bias or cfg.num_channels != 3:
        raise ValueError(f"{cfg_file}: use_swiglu_ffn=True, qkv_bias=False and num_channels != 3 "
                         f"are not supported (got {cfg.use_swiglu_ffn}, {cfg.qkv_bias}, "
                         f"{cfg.num_channels})")
    patch = _int_size(cfg.patch_size, "patch_size")
    kwargs = dict(
        style="dinov2", image_size=int(image_size or _int_size(cfg.image_size, "image_size")),
        patch_size=patch, width=cfg.hidden_size, depth=cfg.num_hidden_layers,
        num_heads=cfg.num_attention_heads, mlp_dim=int(cfg.hidden_size * cfg.mlp_ratio),
        layer_norm_eps=float(cfg.layer_norm_eps), layer_scale_init=float(cfg.layerscale_value),
        mlp_act=cfg.hidden_act)
    if kwargs["image_size"] % patch:
        raise ValueError(f"image_size {kwargs['image_size']} is not a multiple of the "
                         f"checkpoint's patch_size {patch}")

    tensors, source = read_safetensors(folder)
    tensors = {_dinov2_name(k): x for k, x in tensors.items()}
    module = ViT(**kwargs)
    spec = dinov2_spec(cfg.num_hidden_layers)
    problems: list[str] = []
    variables = convert(spec, tensors, expected_shapes(module, _image_example(module.image_size)),
                        problems)
    check_unused(tensors, [spec], problems, source)
    return LoadedModule("ViT", kwargs, variables)


def _dinov2_name(key: str) -> str:
    """Strip a task-model prefix and map transformers 5 names to the hub's."""
    key = key.removeprefix("dinov2.")
    for new, old in _DINOV2_RENAMES:
        key = key.replace(new, old)
    return key


# ----------------------------------------------------------------------------- tokenizer


class ClipTokenizer:
    """CLIP BPE tokenizer with ByteTokenizer's contract.

    ``__call__(texts) -> np.int32 [B, context_length]``: <|startoftext|> ids <|endoftext|>,
    then the tokenizer's pad id (CLIP: <|endoftext|> again), identical to transformers'
    ``tokenizer(texts, padding='max_length', max_length=context_length)``. Too long: ValueError.
    """

    def __init__(self, hf_tokenizer: Any, context_length: int):
        self.hf = hf_tokenizer
        self.context_length = int(context_length)
        self.vocab_size = len(hf_tokenizer)
        self.sot_token_id = int(hf_tokenizer.bos_token_id)
        self.eos_token_id = int(hf_tokenizer.eos_token_id)
        pad = hf_tokenizer.pad_token_id
        self.pad_token_id = int(self.eos_token_id if pad is None else pad)

    def __call__(self, texts: str | Sequence[str]) -> np.ndarray:
        if isinstance(texts, str):
            texts = [texts]
        rows = self.hf(list(texts))["input_ids"]
        out = np.full((len(rows), self.context_length), self.pad_token_id, np.int32)
        for i, (text, ids) in enumerate(zip(texts, rows)):
            if len(ids) > self.context_length:
                raise ValueError(
                    f"instruction {text!r} needs {len(ids)} tokens but the text context_length "
                    f"is {self.context_length}; shorten the instruction")
            out[i, : len(ids)] = ids
        return out


def load_clip_tokenizer(folder: str, context_length: int = 77) -> ClipTokenizer:
    """Folder with vocab.json + merges.txt (or tokenizer.json) -> ClipTokenizer."""
    from transformers import CLIPTokenizer

    have = set(os.listdir(folder)) if os.path.isdir(folder) else set()
    if "tokenizer.json" not in have and not {"vocab.json", "merges.txt"} <= have:
        raise ValueError(f"{folder} has no CLIP tokenizer files (vocab.json and merges.txt, or "
                         f"tokenizer.json)")
    hf = CLIPTokenizer.from_pretrained(folder, local_files_only=True)
    hf.model_max_length = max(int(hf.model_max_length), int(context_length))
    return ClipTokenizer(hf, context_length)
