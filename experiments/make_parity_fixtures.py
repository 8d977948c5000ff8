"""Build the tiny Hugging Face parity fixtures under tests/fixtures/hf/ (needs torch).

    pip install -e '.[parity]'     # torch==2.13.0 (CPU)
    python -m experiments.make_parity_fixtures [--out tests/fixtures/hf]

Writes two folders, each a loadable Hugging Face checkpoint plus the PyTorch outputs on fixed
inputs (``parity.npz``); tests/test_weights.py reads them without torch:
- ``clip_tiny``: a random ``CLIPModel`` (text width 32, vision width 40, 2 layers each,
  32 px images, patch 8) with a home-made byte-level BPE vocabulary in CLIP's format
  (``vocab.json``, ``merges.txt``: bytes, bytes + '</w>', merges, then the start/end-of-text
  tokens) trained on a few robot instructions, and the legacy ``eos_token_id = 2`` of the
  OpenAI checkpoints. Records the tokenizer's ids on 20 instructions, text tokens / pooled /
  embeddings on them, and vision patch tokens / pooled / embeddings at 32x32 (native),
  48x40 and 48x48 (``interpolate_pos_encoding=True``).
- ``dinov2_tiny``: a random ``Dinov2Model`` (width 48, MLP 96, 2 layers, 28 px, patch 7):
  patch tokens and cls at 28x28 (native), 42x35 and 21x21 (position-embedding interpolation
  up and down).
Every parameter is perturbed after init so no bias, norm or layer scale sits at a trivial value.
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np
import torch
from tokenizers import Regex, Tokenizer, models, normalizers, pre_tokenizers, trainers
from transformers import CLIPConfig, CLIPModel, CLIPTokenizer, Dinov2Config, Dinov2Model

VERBS = ["pick up", "grasp", "lift", "grab", "take", "move", "push", "place", "put", "open"]
OBJECTS = ["the red bottle", "the bread", "the orange carrot", "the tissue bag",
           "the chocolate bag", "the box lid", "the blue cup", "the green block"]
PLACES = ["", " on the left", " on the right", " at the top", " by its lower end",
          " by its upper end", " and put it in the box", " next to the plate"]
N_MERGES = 200
WORDS = r"""'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+"""  # CLIP's split
CONTEXT = 77


def instructions(n: int, seed: int) -> list[str]:
    """n instruction strings from a fixed grammar."""
    rng = np.random.default_rng(seed)
    return [f"{rng.choice(VERBS)} {rng.choice(OBJECTS)}{rng.choice(PLACES)}" for _ in range(n)]


def bytes_to_unicode() -> dict[int, str]:
    """GPT-2 / CLIP byte -> printable unicode character table, in CLIP's vocabulary order."""
    printable = (list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1))
                 + list(range(ord("®"), ord("ÿ") + 1)))
    chars, extra = list(printable), 0
    for b in range(256):
        if b not in printable:
            printable.append(b)
            chars.append(256 + extra)
            extra += 1
    return {b: chr(c) for b, c in zip(printable, chars)}


def train_bpe(texts: list[str]) -> tuple[dict[str, int], list[str]]:
    """Tiny byte-level BPE in CLIP's layout -> (vocab token -> id, merges 'a b')."""
    tok = Tokenizer(models.BPE(end_of_word_suffix="</w>", continuing_subword_prefix=""))
    tok.normalizer = normalizers.Sequence(
        [normalizers.NFC(), normalizers.Replace(Regex(r"\s+"), " "), normalizers.Lowercase()])
    tok.pre_tokenizer = pre_tokenizers.Sequence([
        pre_tokenizers.Split(Regex(WORDS), behavior="removed", invert=True),
        pre_tokenizers.ByteLevel(add_prefix_space=False)])
    trainer = trainers.BpeTrainer(vocab_size=2000, show_progress=False, end_of_word_suffix="</w>",
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tok.train_from_iterator(texts, trainer)
    merges = json.loads(tok.to_str())["model"]["merges"][:N_MERGES]
    merges = [m if isinstance(m, str) else " ".join(m) for m in merges]
    base = list(bytes_to_unicode().values())
    tokens = base + [c + "</w>" for c in base] + [m.replace(" ", "") for m in merges]
    tokens += ["<|startoftext|>", "<|endoftext|>"]
    assert len(set(tokens)) == len(tokens), "duplicate BPE tokens"
    return {t: i for i, t in enumerate(tokens)}, merges


@torch.no_grad()
def perturb(model: torch.nn.Module, seed: int) -> None:
    """Add noise to every parameter (vectors get a larger share) so none stays trivial."""
    gen = torch.Generator().manual_seed(seed)
    for p in model.parameters():
        std = 0.1 if p.ndim <= 1 else 0.02
        p.add_(torch.randn(p.shape, generator=gen) * std)


def images(seed: int, b: int, h: int, w: int) -> np.ndarray:
    """Normalised pixels float32 [B, H, W, 3]."""
    return np.random.default_rng(seed).standard_normal((b, h, w, 3)).astype(np.float32)


def nchw(x: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))


def make_clip(out: str) -> None:
    os.makedirs(out, exist_ok=True)
    vocab, merges = train_bpe(instructions(60, seed=0))
    with open(os.path.join(out, "vocab.json"), "w") as f:
        json.dump(vocab, f, ensure_ascii=False)
    with open(os.path.join(out, "merges.txt"), "w") as f:
        f.write("#version: 0.2\n" + "\n".join(merges) + "\n")
    tok = CLIPTokenizer.from_pretrained(out)
    tok.model_max_length = CONTEXT
    tok.save_pretrained(out)
    texts = instructions(17, seed=1) + ["Pick up the RED bottle!", "lift   the cup, then 2 more",
                                        "grasp the crème brûlée"]
    ids = np.asarray(tok(texts, padding="max_length", max_length=CONTEXT)["input_ids"], np.int32)

    config = CLIPConfig(
        text_config=dict(vocab_size=len(vocab), hidden_size=32, intermediate_size=48,
                         num_hidden_layers=2, num_attention_heads=4,
                         max_position_embeddings=CONTEXT, projection_dim=24,
                         bos_token_id=vocab["<|startoftext|>"], eos_token_id=2, pad_token_id=1),
        vision_config=dict(hidden_size=40, intermediate_size=56, num_hidden_layers=2,
                           num_attention_heads=4, image_size=32, patch_size=8, projection_dim=24),
        projection_dim=24)
    torch.manual_seed(0)
    model = CLIPModel._from_config(config, attn_implementation="eager").eval()
    perturb(model, seed=1)
    model.save_pretrained(out, safe_serialization=True)

    rec = {"texts": np.asarray(texts), "token_ids": ids}
    with torch.no_grad():
        t = model.text_model(input_ids=torch.from_numpy(ids).long())
        rec["text_tokens"] = t.last_hidden_state.numpy()
        rec["text_pooled"] = t.pooler_output.numpy()
        rec["text_embed"] = model.text_projection(t.pooler_output).numpy()
        for i, (h, w) in enumerate([(32, 32), (48, 40), (48, 48)]):
            x = images(10 + i, 2, h, w)
            v = model.vision_model(pixel_values=nchw(x),
                                   interpolate_pos_encoding=(h, w) != (32, 32))
            rec[f"images_{h}x{w}"] = x
            rec[f"patch_tokens_{h}x{w}"] = v.last_hidden_state[:, 1:].numpy()
            rec[f"cls_{h}x{w}"] = v.pooler_output.numpy()
            rec[f"embed_{h}x{w}"] = model.visual_projection(v.pooler_output).numpy()
    np.savez_compressed(os.path.join(out, "parity.npz"), **rec)


def make_dinov2(out: str) -> None:
    os.makedirs(out, exist_ok=True)
    config = Dinov2Config(hidden_size=48, num_hidden_layers=2, num_attention_heads=4,
                          mlp_ratio=2, image_size=28, patch_size=7, layerscale_value=0.7)
    torch.manual_seed(0)
    model = Dinov2Model._from_config(config, attn_implementation="eager").eval()
    perturb(model, seed=2)
    model.save_pretrained(out, safe_serialization=True)
    rec = {}
    with torch.no_grad():
        for i, (h, w) in enumerate([(28, 28), (42, 35), (21, 21)]):
            x = images(20 + i, 2, h, w)
            o = model(pixel_values=nchw(x))
            rec[f"images_{h}x{w}"] = x
            rec[f"patch_tokens_{h}x{w}"] = o.last_hidden_state[:, 1:].numpy()
            rec[f"cls_{h}x{w}"] = o.pooler_output.numpy()
    np.savez_compressed(os.path.join(out, "parity.npz"), **rec)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=os.path.join("tests", "fixtures", "hf"))
    args = parser.parse_args()
    make_clip(os.path.join(args.out, "clip_tiny"))
    make_dinov2(os.path.join(args.out, "dinov2_tiny"))
    for name in ("clip_tiny", "dinov2_tiny"):
        folder = os.path.join(args.out, name)
        size = sum(os.path.getsize(os.path.join(folder, f)) for f in os.listdir(folder))
        print(f"{folder}: {sorted(os.listdir(folder))} {size / 1e3:.0f} kB")


if __name__ == "__main__":
    main()
