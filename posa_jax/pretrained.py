"""Put pretrained CLIP / DINOv2 weights (``posa_jax.weights``) into a policy's parameter tree.

``config.pretrained.clip`` replaces the ``text`` and ``clip_vision`` subtrees, and
``config.pretrained.dino`` the ``dino`` subtree. The checkpoint's architecture must equal the
config's (width, depth, heads, MLP width, patch size, projection size, vocabulary, context,
end-of-text id): a mismatch is a ValueError listing every differing key, never a silent resize.
Position embeddings are interpolated at load time to ``config.model.*.image_size``.
"""

from __future__ import annotations

import jax
import numpy as np

from posa_jax import weights

_VIT_KEYS = ("patch_size", "width", "depth", "num_heads", "mlp_dim", "embed_dim", "image_size")
_TEXT_KEYS = ("vocab_size", "context_length", "width", "depth", "num_heads", "mlp_dim",
              "embed_dim", "eos_token_id")


def _diff(loaded: dict, wanted, keys, where: str, folder: str) -> list[str]:
    return [f"config.model.{where}.{k}={wanted[k]!r} but {folder} has {loaded[k]!r}"
            for k in keys if k in loaded and k in wanted and loaded[k] != wanted[k]]


def _replace(params: dict, name: str, new: dict, folder: str) -> None:
    old = params[name]
    if jax.tree.structure(old) != jax.tree.structure(new):
        raise ValueError(f"{folder}: its {name} parameters do not have the policy's structure")
    bad = [f"{jax.tree_util.keystr(p)}: {np.shape(a)} vs {np.shape(b)}"
           for (p, a), b in zip(jax.tree_util.tree_flatten_with_path(old)[0],
                                jax.tree.leaves(new)) if np.shape(a) != np.shape(b)]
    if bad:
        raise ValueError(f"{folder}: shape mismatches in {name}: " + "; ".join(bad[:10]))
    params[name] = jax.tree.map(lambda a, b: np.asarray(b, np.float32), old, new)


def load_pretrained_into(params: dict, config) -> dict:
    """A copy of ``params`` with the configured pretrained subtrees swapped in."""
    out = dict(params)
    m = config.model
    problems: list[str] = []
    if config.pretrained.clip:
        folder = config.pretrained.clip
        w = weights.load_clip(folder, image_size=m.clip_vision.image_size)
        problems += _diff(w.vision.kwargs, m.clip_vision, _VIT_KEYS, "clip_vision", folder)
        problems += _diff(w.text.kwargs, m.text, _TEXT_KEYS, "text", folder)
        if not problems:
            _replace(out, "clip_vision", w.vision.variables["params"], folder)
            _replace(out, "text", w.text.variables["params"], folder)
    if config.pretrained.dino:
        folder = config.pretrained.dino
        if "dino" not in out:
            raise ValueError("config.pretrained.dino is set but config.model.vision_backbone is "
                             f"{m.vision_backbone!r} (no DINOv2 in this policy)")
        w = weights.load_dinov2(folder, image_size=m.dino.image_size)
        problems += _diff(w.kwargs, m.dino, _VIT_KEYS, "dino", folder)
        if not problems:
            _replace(out, "dino", w.variables["params"], folder)
    if problems:
        raise ValueError("pretrained weights do not match the config:\n  " + "\n  ".join(problems))
    return out
