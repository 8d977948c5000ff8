"""What reaches the flow transformer when the distractors around a training scene's target move.

    python -m notes.overfit_scenes.first_chunk_change_cpu --runs runs --data-dir runs/overfit_data \
        --names t1_posa,t1_hard_gate_rel [--change new_distractors] [--episodes 23] [--out F]

For each run and each of its training demos: the first frame of the demo's own scene and of the
same scene with one thing changed (``robustness_cpu.CHANGES``: the target where the demo had
it, the arm at the same start). Per run it reports, pooled over the demos:
  - ``gate_mean``: the refine gate's mean over the DINOv2 patches; ``kept``: the fraction of
    patches it keeps (hard gates: gate > 0; the soft gate: weight above half the camera's
    largest, the patches ``hard_relative`` at 0.5 would keep), and ``kept_jaccard`` how much
    the kept sets of the two scenes overlap (intersection / union, per camera);
  - ``token_change_kept`` / ``token_change_rest``: ||F_ref' - F_ref|| / ||F_ref|| over the
    patches kept in both scenes / kept in neither (0 when a hard gate zeroes them in both);
  - ``chunk_change``: the mean absolute change of the first chunk's joint targets (rad) between
    the two scenes with the same flow noise, beside ``chunk_noise``, the change between two
    noise draws in the training scene: the sampler's own spread, for scale;
  - ``kept_redrawn``: the fraction of the patches kept in both scenes whose pixels differ at
    all between the two first frames (the change reaching inside the cut: a distractor's edge,
    its shadow), and ``pixel_change_kept`` their mean absolute pixel change (0-255);
  - ``same_kept``: the fraction of demos whose kept sets are the same in both scenes on every
    camera, and ``chunk_change_same_kept`` the chunk change over those demos alone (NaN when
    there is none).
A hard gate hides the rest of the image only from the flow transformer: the DINOv2 tokens it
keeps are computed by attention over every patch, so a change anywhere can reach them, unless
``refine_mask_input`` blanks DINOv2's input outside the cut too. Then a demo whose kept set and
kept pixels stay the same gets exactly the same first chunk.
Writes JSON (``--out``, default ``notes/overfit_scenes/first_chunk_change_cpu.json``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys


import posa_jax  # noqa: E402,F401  (XLA CPU flag before jax)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from posa_jax.closed_loop_checks import demo_trials  # noqa: E402
from posa_jax.diagnose import JOINTS, first_images  # noqa: E402
from posa_jax import loading  # noqa: E402
from posa_jax.data import rlds  # noqa: E402
from posa_jax.models.policy import PosAPolicy, gate_maps  # noqa: E402
from posa_jax.provenance import provenance  # noqa: E402
from posa_jax.sim.env import GraspEnv  # noqa: E402
from notes.overfit_scenes.robustness_cpu import CHANGES  # noqa: E402

CHANGED = [c for c in CHANGES if c != "training_scene"]   # the changes to compare against


def relative_change(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """||b - a|| / ||a|| over the patches where ``mask`` [..., N] holds (tokens [..., N, D]);
    0 where both are zero, NaN when the mask is empty."""
    if not mask.any():
        return float("nan")
    num, den = np.linalg.norm((b - a)[mask]), np.linalg.norm(a[mask])
    return 0.0 if num == 0.0 else float(num / max(den, 1e-12))


def patch_pixel_change(a: np.ndarray, b: np.ndarray, patch: int) -> tuple[np.ndarray, np.ndarray]:
    """Two uint8 views [C, H, W, 3] -> per patch (row-major, [C, N]) whether any pixel differs
    and the mean absolute pixel difference (0-255)."""
    c, h, w, _ = a.shape
    d = np.abs(a.astype(np.int16) - b.astype(np.int16)).astype(np.float32)
    d = d.reshape(c, h // patch, patch, w // patch, patch, 3).transpose(0, 1, 3, 2, 4, 5)
    d = d.reshape(c, (h // patch) * (w // patch), -1)
    return d.max(axis=-1) > 0, d.mean(axis=-1)


def mean_of_defined(values) -> float:
    """The mean over the values that are not NaN; NaN (without numpy's warning) when none is."""
    v = np.asarray(values, float)
    v = v[~np.isnan(v)]
    return float(v.mean()) if v.size else float("nan")


def jaccard(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boolean masks (1 when both are empty)."""
    union = np.logical_or(a, b).sum()
    return 1.0 if union == 0 else float(np.logical_and(a, b).sum() / union)


def one_run(run_dir: str, data_dir: str, change: dict, episodes: int) -> dict:
    cfg, folder = loading.load_checkpoint(run_dir)
    env = GraspEnv(loading.sim_of(cfg))
    pol, params, tok = loading.build_learned(cfg, folder, env, 10, loading.prefix_of(cfg)).parts()
    ds = rlds.load_dataset(data_dir, cfg.data.name, "train")
    eps = [ds[i] for i in range(min(episodes, len(ds)))]
    render = first_images(env)
    trials = [demo_trials(env, eps, **kw) for kw in ({}, change)]   # (scenes, keys, names)
    views = [np.asarray(render(keys, scenes)) for scenes, keys, _ in trials]
    encode = jax.jit(lambda im, t: pol.model.apply({"params": params}, im, t,
                                                   method=PosAPolicy.encode))
    chunk = jax.jit(lambda o, t, r: pol.chunk(params, o, t, r)[0])
    soft = cfg.model.refine_gate == "soft"
    patch = (cfg.model.dino if cfg.model.vision_backbone == "dino" else cfg.model.clip_vision
             ).patch_size                                   # the refined tokens' grid
    rows = []
    for b, ep in enumerate(eps):
        tokens = jnp.asarray(tok([ep["language_instruction"]]))
        state = jnp.asarray(ep["state"][0][None])
        enc = [encode(jnp.asarray(v[b:b + 1]), tokens) for v in views]
        f = [np.asarray(e["refined"])[0] for e in enc]              # [C, N, D]
        w = [np.asarray(e["refine_weights"])[0] for e in enc]       # [C, N]
        kept = [(np.asarray(gate_maps(jnp.asarray(x), "hard_relative", 0.5)) if soft else x) > 0
                for x in w]
        both, neither = kept[0] & kept[1], ~(kept[0] | kept[1])
        acts = [np.asarray(chunk(dict(images=jnp.asarray(v[b:b + 1]), state=state), tokens,
                                 jax.random.PRNGKey(k)))[0, :, JOINTS]
                for v, k in ((views[0], 0), (views[1], 0), (views[0], 1))]
        redrawn, pixels = patch_pixel_change(views[0][b], views[1][b], patch)
        same = bool(np.array_equal(kept[0], kept[1]))
        moved = float(np.abs(acts[1] - acts[0]).mean())
        rows.append(dict(gate_mean=float(w[0].mean()), kept=float(kept[0].mean()),
                         kept_jaccard=float(np.mean([jaccard(kept[0][c], kept[1][c])
                                                     for c in range(len(w[0]))])),
                         token_change_kept=relative_change(f[0], f[1], both),
                         token_change_rest=relative_change(f[0], f[1], neither),
                         kept_redrawn=float(redrawn[both].mean()) if both.any() else np.nan,
                         pixel_change_kept=float(pixels[both].mean()) if both.any() else np.nan,
                         chunk_change=moved,
                         chunk_noise=float(np.abs(acts[2] - acts[0]).mean()),
                         same_kept=float(same),
                         chunk_change_same_kept=moved if same else float("nan")))
    return dict(refine_gate=cfg.model.get("refine_gate", "soft"),
                refine_stop_gradient=bool(cfg.model.get("refine_stop_gradient", False)),
                refine_mask_input=bool(cfg.model.get("refine_mask_input", False)),
                demos=len(rows), **{k: mean_of_defined([r[k] for r in rows]) for k in rows[0]})


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", required=True, help="folder of the trained runs")
    ap.add_argument("--data-dir", required=True, help="the runs' training data")
    ap.add_argument("--names", required=True, help="comma list of runs under --runs")
    ap.add_argument("--change", default="new_distractors",
                    help=f"one of {', '.join(CHANGED)}")
    ap.add_argument("--episodes", type=int, default=23, help="training demos")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)),
                                                  "first_chunk_change_cpu.json"))
    a = ap.parse_args(argv)
    if a.change not in CHANGED:
        ap.error(f"--change {a.change!r}; valid: {', '.join(CHANGED)}")
    names = [n for n in a.names.split(",") if n]
    missing = [n for n in names if not os.path.isdir(os.path.join(a.runs, n))]
    if missing:
        ap.error(f"no trained run(s) {missing} under {a.runs}")
    out = dict(provenance(), what=__doc__.splitlines()[0], change=a.change,
               change_args=CHANGES[a.change][1], runs={})
    for n in names:
        out["runs"][n] = one_run(os.path.join(a.runs, n), a.data_dir, CHANGES[a.change][1],
                                 a.episodes)
        print(n, json.dumps(out["runs"][n]), flush=True)
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    with open(a.out, "w") as fh:
        json.dump(out, fh, indent=1)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
