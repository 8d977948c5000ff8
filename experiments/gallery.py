"""Gallery of rendered scenes: one row per evaluation condition, head | wrist camera side by side.

    python -m experiments.gallery [--size 128] [--seed 1000000000] [--out PATH]

Scenes come from ``posa_jax.sim.scene.sample`` (evaluation seeds) and images from
``GraspEnv.observe`` (so exactly what the policy sees, via ``posa_jax.sim.render``) at the
reset pose. Each row is labelled with its condition and the target object. A third column shows
the head camera's segmentation (geom ids as random colours) to check what is visible.
Saves experiments/results/gallery.png.
"""

from __future__ import annotations

import argparse
import os


import posa_jax  # noqa: E402,F401
import jax  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image, ImageDraw  # noqa: E402

from posa_jax.sim import objects, render, scene  # noqa: E402
from posa_jax.sim.defaults import sim_config  # noqa: E402
from posa_jax.sim.env import GraspEnv  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))


def seg_colors(seg: np.ndarray) -> np.ndarray:
  """[H,W] geom ids -> [H,W,3] uint8, a fixed random colour per id, black background."""
  palette = np.random.default_rng(0).integers(40, 256, (1024, 3)).astype(np.uint8)
  out = palette[np.clip(seg, 0, 1023)]
  out[seg < 0] = 0
  return out


def render_condition(env, condition, seed, size):
  prior = scene.make_prior(condition, num_slots=env.cfg.num_slots)
  key = scene.seed_key(seed)
  sc = scene.sample(key, prior)
  state = env.reset(jax.random.fold_in(key, 1), sc)
  obs = env.observe(state)
  m = env.model_for(sc)
  seg = render.render(m, state.data, env.render_params(m, sc), (int(env.ids.cam[0]),),
                      size, size)["seg"][0]
  target = objects.CATALOG[int(sc.obj_id[0])].name if hasattr(objects, "CATALOG") else \
      str(int(sc.obj_id[0]))
  return np.asarray(obs["head_image"]), np.asarray(obs["wrist_image"]), np.asarray(seg), target


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--size", type=int, default=128)
  ap.add_argument("--seed", type=int, default=scene.EVAL_SEEDS[0])
  ap.add_argument("--out", default=os.path.join(HERE, "results", "gallery.png"))
  args = ap.parse_args(argv)
  cfg = sim_config()
  cfg.image_size = args.size
  cfg.num_slots = max(cfg.num_slots, 1 + max(scene.CONDITION_DISTRACTORS.values()))
  env = GraspEnv(cfg)
  label_w, pad, S = 150, 4, args.size
  rows = []
  for i, cond in enumerate(scene.CONDITIONS):
    head, wrist, seg, target = render_condition(env, cond, args.seed + i, S)
    row = Image.new("RGB", (label_w + 3 * (S + pad), S + pad), (255, 255, 255))
    for k, im in enumerate((head, wrist, seg_colors(seg))):
      row.paste(Image.fromarray(im), (label_w + k * (S + pad), pad // 2))
    ImageDraw.Draw(row).text((6, S // 2 - 12), f"{cond}\ntarget: {target}", fill=(0, 0, 0))
    rows.append(row)
    print(cond, target, flush=True)
  head = Image.new("RGB", (rows[0].width, 18), (255, 255, 255))
  for k, name in enumerate(("head", "wrist", "head segmentation")):
    ImageDraw.Draw(head).text((label_w + k * (S + pad) + 4, 3), name, fill=(0, 0, 0))
  out = Image.new("RGB", (rows[0].width, head.height + sum(r.height for r in rows)), "white")
  out.paste(head, (0, 0))
  for i, r in enumerate(rows):
    out.paste(r, (0, head.height + i * r.height))
  os.makedirs(os.path.dirname(args.out), exist_ok=True)
  out.save(args.out)
  print("wrote", args.out)


if __name__ == "__main__":
  main()
