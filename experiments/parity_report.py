"""Max-abs differences of our CLIP / DINOv2 modules from the recorded PyTorch transformers
outputs on the committed tiny fixtures (fp32, whatever device JAX runs on).

    python -m experiments.parity_report [--out experiments/results/parity.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")

import posa_jax  # noqa: E402,F401  (XLA CPU flag)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from posa_jax import weights  # noqa: E402

FIXTURES = os.path.join(ROOT, "tests", "fixtures", "hf")


def err(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a, np.float32) - np.asarray(b, np.float32))))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(ROOT, "experiments/results/parity.json"))
    args = ap.parse_args()
    out = dict(device=jax.devices()[0].device_kind, jax=jax.__version__,
               python=platform.python_version(),
               commit=subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, text=True,
                                     capture_output=True).stdout.strip(), max_abs={})
    clip = weights.load_clip(os.path.join(FIXTURES, "clip_tiny"))
    ref = dict(np.load(os.path.join(FIXTURES, "clip_tiny", "parity.npz")))
    text = clip.text.build().apply(clip.text.variables, jnp.asarray(ref["token_ids"]))
    for ours, theirs in (("tokens", "text_tokens"), ("pooled", "text_pooled"),
                         ("embed", "text_embed")):
        out["max_abs"][f"clip_text_{ours}"] = err(text[ours], ref[theirs])
    for size in ("32x32", "48x40", "48x48"):
        v = clip.vision.build().apply(clip.vision.variables, jnp.asarray(ref[f"images_{size}"]))
        for key in ("patch_tokens", "cls", "embed"):
            out["max_abs"][f"clip_vision_{key}_{size}"] = err(v[key], ref[f"{key}_{size}"])
    tok = weights.load_clip_tokenizer(os.path.join(FIXTURES, "clip_tiny"))
    out["tokenizer_ids_identical"] = bool(np.array_equal(tok(list(ref["texts"])),
                                                         ref["token_ids"]))
    dino = weights.load_dinov2(os.path.join(FIXTURES, "dinov2_tiny"))
    ref = dict(np.load(os.path.join(FIXTURES, "dinov2_tiny", "parity.npz")))
    for size in ("28x28", "42x35", "21x21"):
        v = dino.build().apply(dino.variables, jnp.asarray(ref[f"images_{size}"]))
        for key in ("patch_tokens", "cls"):
            out["max_abs"][f"dinov2_{key}_{size}"] = err(v[key], ref[f"{key}_{size}"])
    out["worst"] = max(out["max_abs"].values())
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
