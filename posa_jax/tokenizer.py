"""Tokenizers: instruction strings -> fixed-length int32 token ids.

Two kinds, one contract (``__call__(texts) -> np.ndarray int32 [B, context_length]``):
- ``ByteTokenizer``: UTF-8 bytes plus start/end-of-text ids, for randomly initialised text
  towers (the sim configs). Needs no vocabulary files.
- the CLIP BPE tokenizer from a Hugging Face folder (``posa_jax.weights.load_clip_tokenizer``),
  for pretrained CLIP text towers.
Both end each sequence with ``eos_token_id`` (the text tower pools there) and pad after it.
A text that does not fit the context raises ``ValueError`` instead of being cut silently.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np


@dataclass(frozen=True)
class ByteTokenizer:
    """Bytes 0..255 map to ids 0..255; SOT = 256, EOT = 257, pad = 0 (after EOT, never read)."""

    context_length: int = 77

    vocab_size: int = 258
    sot_token_id: int = 256
    eos_token_id: int = 257

    def __call__(self, texts: str | Sequence[str]) -> np.ndarray:
        if isinstance(texts, str):
            texts = [texts]
        out = np.zeros((len(texts), self.context_length), np.int32)
        for i, text in enumerate(texts):
            ids = [self.sot_token_id, *text.encode("utf-8"), self.eos_token_id]
            if len(ids) > self.context_length:
                raise ValueError(
                    f"instruction {text!r} needs {len(ids)} tokens but the text context_length is "
                    f"{self.context_length}; shorten the instruction or raise "
                    f"config.model.text.context_length")
            out[i, : len(ids)] = ids
        return out


def make_tokenizer(config):
    """The tokenizer named by ``config.model.tokenizer`` ("byte" or "clip")."""
    kind = config.model.tokenizer
    ctx = config.model.text.context_length
    if kind == "byte":
        return ByteTokenizer(ctx)
    if kind == "clip":
        if not config.pretrained.clip:
            raise ValueError("config.model.tokenizer='clip' needs the CLIP folder: pass "
                             "--config.pretrained.clip=/path/to/clip-vit-base-patch16")
        from posa_jax.weights import load_clip_tokenizer
        return load_clip_tokenizer(config.pretrained.clip, context_length=ctx)
    raise ValueError(f"config.model.tokenizer={kind!r}; valid: 'byte', 'clip'")
