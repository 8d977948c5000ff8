"""Renderer throughput: our batched ray caster vs vmapped ``mjx.ray`` (geom id only) as the peer.

    python -m experiments.bench_render            # GPU: 2 cams 96x96 at 1024 envs + other sizes
    python -m experiments.bench_render --quick    # CPU smoke run (tiny sizes), same code path

Scene: the world's MJCF (``posa_jax.sim.assets``) at its home keyframe with every object slot
placed on the table (so arm, gripper, table, floor and all objects are in view). Both renderers
cast the same rays (one per pixel centre of the head and wrist cameras); an env-frame is one
env's images from both cameras. Writes JSON (device, versions, git commit, per-size numbers,
and the geom-id agreement between the two renderers) to experiments/results/bench_render.json
(``--out`` to change; results are written after each case so a crash keeps earlier ones).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import time
import traceback


import posa_jax  # noqa: E402,F401  (XLA CPU flag before jax starts)


def _drop_unknown_cpu_flag():
  """jaxlib >= 0.11 no longer knows --xla_cpu_use_fusion_emitters and aborts on it (seen
  with jax 0.11.2 on the GPU machine); drop it there before the backend starts."""
  from importlib.metadata import version
  try:
    major, minor = (int(x) for x in version("jaxlib").split(".")[:2])
  except Exception:  # noqa: BLE001
    return
  if (major, minor) >= (0, 11):
    flags = os.environ.get("XLA_FLAGS", "").split()
    os.environ["XLA_FLAGS"] = " ".join(
        f for f in flags if not f.startswith("--xla_cpu_use_fusion_emitters"))


_drop_unknown_cpu_flag()
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from mujoco import mjx  # noqa: E402

from posa_jax.provenance import provenance  # noqa: E402
from posa_jax.sim import render as R  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))


def world_scene():
  """(mj_model, mj_data, cam_ids): the world's model, objects placed in the workspace."""
  from posa_jax.sim import assets
  m = assets.load_model()
  d = mujoco.MjData(m)
  mujoco.mj_resetDataKeyframe(m, d, 0)
  ids = assets.model_ids(m)
  cx, cy = assets.WORKSPACE_CENTER
  offsets = [(0, 0), (-0.1, 0.15), (0.1, -0.15), (-0.12, -0.12), (0.12, 0.15), (0.0, 0.2)]
  for k, q in enumerate(ids.obj_qpos):
    dx, dy = offsets[k % len(offsets)]
    d.qpos[q:q + 3] = [cx + dx, cy + dy, 0.03]
  mujoco.mj_forward(m, d)
  return m, d, tuple(int(c) for c in ids.cam)


def batch_data(m, d, num_envs, seed=0):
  """[E]-batched mjx.Data: small random joint offsets so envs differ; positions computed."""
  mx = mjx.put_model(m)
  dx = mjx.put_data(m, d)
  rng = np.random.default_rng(seed)
  qpos = np.asarray(d.qpos, np.float32)[None] + np.zeros((num_envs, m.nq), np.float32)
  qpos[:, :7] += rng.normal(0.0, 0.05, (num_envs, 7)).astype(np.float32)

  @jax.jit
  @jax.vmap
  def fk(q):
    dd = dx.replace(qpos=q)
    dd = mjx.kinematics(mx, dd)
    return mjx.camlight(mx, dd)

  return mx, jax.device_put(fk(jnp.asarray(qpos)))


def time_fn(fn, args, min_time, max_iters):
  """Mean seconds per call after one warm-up (compile) call; also returns the compile time."""
  t0 = time.perf_counter()
  jax.block_until_ready(fn(*args))
  compile_s = time.perf_counter() - t0
  n, t0 = 0, time.perf_counter()
  while n < max_iters and (n == 0 or time.perf_counter() - t0 < min_time):
    jax.block_until_ready(fn(*args))
    n += 1
  return (time.perf_counter() - t0) / n, compile_s


def ours_fn(mx, cams, h, w, shadows, ray_chunk):
  def one(d, p):
    out = R.render(mx, d, p, cams, h, w, shadows=shadows, ray_chunk=ray_chunk)
    return out["rgb"], out["seg"], out["depth"]
  return jax.jit(jax.vmap(one))


def mjx_ray_fn(mx, cams, h, w):
  """Peer: geom id (and distance) per pixel via vmapped mjx.ray, same rays as ours."""
  group = (1, 1, 1, 0, 0, 0)

  def one(d):
    K, pose = R.camera_matrices(mx, d, cams, h, w)
    o, v, _ = R.camera_rays(K, pose, h, w)
    ray = functools.partial(mjx.ray, mx, d, geomgroup=group)
    o = jnp.broadcast_to(o, v.shape)
    dist, gid = jax.vmap(ray)(o.reshape(-1, 3), v.reshape(-1, 3))
    return dist.reshape(len(cams), h, w), gid.reshape(len(cams), h, w)
  return jax.jit(jax.vmap(one))


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--quick", action="store_true", help="tiny CPU run")
  ap.add_argument("--out", default=os.path.join(HERE, "results", "bench_render.json"))
  ap.add_argument("--min-time", type=float, default=2.0, help="seconds timed per case")
  ap.add_argument("--no-peer", action="store_true", help="skip the mjx.ray peer")
  args = ap.parse_args(argv)

  if args.quick:
    cases = [dict(envs=4, size=32), dict(envs=8, size=32, ray_chunk=1024),
             dict(envs=4, size=32, shadows=True)]
    max_iters = 5
  else:
    cases = [dict(envs=1024, size=96), dict(envs=1024, size=96, shadows=True),
             dict(envs=1024, size=96, ray_chunk=4608), dict(envs=256, size=96),
             dict(envs=4096, size=96), dict(envs=1024, size=64), dict(envs=1024, size=128)]
    max_iters = 50
  m, d, cams = world_scene()
  result = dict(
      benchmark="render", **provenance(),
      scene=dict(ngeom=int(m.ngeom), cameras=list(cams)), quick=args.quick,
      note="env-frames/s = envs * (both cameras) rendered per second", cases=[])
  os.makedirs(os.path.dirname(args.out), exist_ok=True)

  def save():
    with open(args.out, "w") as f:
      json.dump(result, f, indent=2)

  for case in cases:
    E, S = case["envs"], case["size"]
    shadows, chunk = case.get("shadows", False), case.get("ray_chunk")
    row = dict(envs=E, height=S, width=S, cameras=len(cams), shadows=shadows, ray_chunk=chunk)
    try:
      mx, dxb = batch_data(m, d, E)
      params = jax.device_put(jax.tree_util.tree_map(
          lambda x: jnp.broadcast_to(x, (E,) + x.shape), R.default_params(m)))
      fn = ours_fn(mx, cams, S, S, shadows, chunk)
      sec, comp = time_fn(fn, (dxb, params), args.min_time, max_iters)
      row.update(ours_s=sec, ours_env_frames_per_s=E / sec, ours_compile_s=comp)
      print(f"ours   E={E} {S}x{S} shadows={shadows} chunk={chunk}: {E / sec:,.0f} env-frames/s"
            f" (compile {comp:.1f}s)", flush=True)
      peer_done = any(r.get("peer_env_frames_per_s") and r["envs"] == E and r["height"] == S
                      for r in result["cases"])
      if not args.no_peer and not shadows and chunk is None and not peer_done:
        pfn = mjx_ray_fn(mx, cams, S, S)
        psec, pcomp = time_fn(pfn, (dxb,), args.min_time, max_iters)
        row.update(peer_s=psec, peer_env_frames_per_s=E / psec, peer_compile_s=pcomp,
                   speedup=psec / sec)
        _, seg, _ = fn(dxb, params)
        _, pgid = pfn(dxb)
        row["seg_agreement_vs_mjx_ray"] = float(jnp.mean(seg == pgid))
        print(f"mjx.ray E={E} {S}x{S}: {E / psec:,.0f} env-frames/s (compile {pcomp:.1f}s); "
              f"seg agreement {row['seg_agreement_vs_mjx_ray']:.4f}", flush=True)
    except Exception as e:  # noqa: BLE001  (OOM at big sizes: record and go on)
      row["error"] = f"{type(e).__name__}: {str(e)[:500]}"
      traceback.print_exc()
    result["cases"].append(row)
    save()
  print("wrote", args.out)


if __name__ == "__main__":
  main()
