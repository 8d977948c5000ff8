"""Batched pure-JAX ray-cast renderer for MJX scenes: RGB, geom segmentation and depth.

One ray per pixel centre, analytic intersection with every visible primitive (plane, sphere,
capsule, ellipsoid, cylinder, box; meshes and height fields are skipped), nearest hit,
Lambertian shading under one directional light plus an ambient term, optional hard shadows,
and procedural checker / stripe patterns on up to a few "pattern" geoms (table and floor).

Usage::

    params = default_params(mj_model)                       # per-scene appearance, a pytree
    fn = jax.jit(render, static_argnames=("cam_ids", "height", "width"))
    out = fn(mjx_model, mjx_data, params, cam_ids=(0, 1), height=96, width=96)
    # batched over envs: jax.vmap(lambda d, p: render(m, d, p, (0, 1), 96, 96))(datas, params)

Visibility rule (matches MuJoCo's default ``mjvOption``: geom groups 0, 1, 2 drawn, 3-5 not;
geoms with alpha 0 are not drawn): a geom is rendered iff ``geom_group < 3`` (static, read
from the model) and ``params.geom_visible`` (default ``rgba alpha > 0``; per scene, so
unused object slots can be hidden without touching the model). Colour follows MuJoCo: the
geom's rgba unless it is the default (0.5, 0.5, 0.5, 1) and the geom has a material, then the
material's rgba. Alpha is otherwise ignored (no transparency).

Camera convention (the one ``posa_jax.anchors`` uses): intrinsics from ``cam_fovy`` (vertical
field of view, square pixels, like MuJoCo); pixel (row i, col j) covers [j, j+1) x [i, i+1)
in (u, v) and has its centre at (j + 0.5, i + 0.5), so cx = W / 2, cy = H / 2; a point
p_cam = pose^-1 p_world projects to (u, v) = (fx x / z + cx, fy y / z + cy) and lands in
pixel (floor(v), floor(u)). Rays go through pixel centres, like OpenGL's rasterizer. Row 0 is the
top of the image, as in ``mujoco.Renderer``. Depth is the z-depth in metres (distance along
the optical axis, like MuJoCo's depth buffer); background pixels get ``zfar`` and seg -1.
Hits closer than ``znear`` or farther than ``zfar`` (z-depth) are clipped, as MuJoCo does.

Speed structure: the nearest-hit pass is, per primitive type, one dense [rays, geoms]
elementwise test followed by a min-reduction over geoms. Distance and geom index are packed
into one int32 key (the float bits of t with the low bits replaced by the geom index; t > 0
so int order equals float order), so the reduction is a single ``min`` that XLA can fuse with
the test (no rays x geoms buffer is needed). A camera's ray origin is moved into each geom's
frame once, not per ray; shadow rays (``shadows=True``: one ray from each hit towards the light,
any visible geom occludes) share one direction, moved into each geom's frame once. The low bits cost a relative
depth error below 2^-(23 - bits) (bits = ceil(log2(#visible geoms)), e.g. 4e-6 for 32 geoms),
and ties closer than that resolve to the lower geom index. ``ray_chunk`` splits the rays of
one env into chunks processed by ``lax.map`` if memory is tight.
"""

from __future__ import annotations

from typing import Sequence

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from posa_jax.sim import render_geom as rg

PATTERN_PLAIN, PATTERN_CHECKER, PATTERN_STRIPES = 0, 1, 2
_INT_MAX = np.int32(np.iinfo(np.int32).max)
_SHADOW_EPS = 1e-3


@flax.struct.dataclass
class RenderParams:
  """Per-scene appearance (a pytree; vmap over a leading env axis for batches).

  geom_rgb [G,3] float32 in [0,1]; geom_visible [G] bool; light_dir [3] direction the light
  travels (world, like MuJoCo's ``light/dir``); light_rgb [3]; light_intensity [] ; ambient
  [3]; background [3]; pattern_geom [P] int32 geom ids (-1 = unused slot; by default slot 0
  is the table, slot 1 the floor); pattern_id [P] int32 (0 plain, 1 checker, 2 stripes);
  pattern_rgb_a, pattern_rgb_b [P,3]; pattern_scale [P] float32 cell width in metres (in the
  geom's local x/y); znear, zfar [] float32 clip distances in metres (z-depth).
  """
  geom_rgb: jax.Array
  geom_visible: jax.Array
  light_dir: jax.Array
  light_rgb: jax.Array
  light_intensity: jax.Array
  ambient: jax.Array
  background: jax.Array
  pattern_geom: jax.Array
  pattern_id: jax.Array
  pattern_rgb_a: jax.Array
  pattern_rgb_b: jax.Array
  pattern_scale: jax.Array
  znear: jax.Array
  zfar: jax.Array


def _geom_id(mj_model, name_or_id, keyword) -> int:
  """Geom id from an int, a name, or (None) the first geom whose name contains keyword."""
  import mujoco  # only needed on the host, when building params
  if isinstance(name_or_id, (int, np.integer)):
    return int(name_or_id)
  if isinstance(name_or_id, str):
    return int(mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, name_or_id))
  for i in range(mj_model.ngeom):
    name = mujoco.mj_id2name(mj_model, mujoco.mjtObj.mjOBJ_GEOM, i) or ""
    if keyword in name.lower():
      return i
  return -1


def geom_rgba(mj_model) -> np.ndarray:
  """[G,4] colour MuJoCo's visualizer uses: geom rgba, or the material's if rgba is default."""
  rgba = np.array(mj_model.geom_rgba, np.float32)
  matid = np.array(mj_model.geom_matid)
  default = np.all(np.isclose(rgba, [0.5, 0.5, 0.5, 1.0]), axis=1)
  use_mat = (matid >= 0) & default
  rgba[use_mat] = np.array(mj_model.mat_rgba, np.float32)[matid[use_mat]]
  return rgba


def default_params(mj_model, table=None, floor=None) -> RenderParams:
  """RenderParams from a host ``mujoco.MjModel``.

  table / floor: geom id or name; None picks the first geom whose name contains "table" /
  "floor" (-1 if none). Lighting: the model's first light (direction and diffuse colour), or
  a slanted white light if it has none; MuJoCo's headlight is folded into the ambient term
  (ambient = headlight ambient + light ambient + half the headlight diffuse).
  """
  rgba = geom_rgba(mj_model)
  vis = mj_model.vis
  if mj_model.nlight > 0:
    ldir = np.array(mj_model.light_dir[0], np.float32)
    lrgb = np.array(mj_model.light_diffuse[0], np.float32)
    lamb = np.array(mj_model.light_ambient[0], np.float32)
  else:
    ldir = np.array([0.3, 0.2, -1.0], np.float32)
    lrgb = np.full(3, 0.7, np.float32)
    lamb = np.zeros(3, np.float32)
  ldir = ldir / max(np.linalg.norm(ldir), 1e-9)
  ambient = np.array(vis.headlight.ambient, np.float32) + lamb + 0.5 * np.array(
      vis.headlight.diffuse, np.float32)
  pg = np.array([_geom_id(mj_model, table, "table"), _geom_id(mj_model, floor, "floor")],
                np.int32)
  base = np.where(pg[:, None] >= 0, rgba[np.maximum(pg, 0), :3], 0.5).astype(np.float32)
  extent = float(mj_model.stat.extent)
  return RenderParams(
      geom_rgb=jnp.asarray(rgba[:, :3], jnp.float32),
      geom_visible=jnp.asarray(rgba[:, 3] > 0.0),
      light_dir=jnp.asarray(ldir, jnp.float32),
      light_rgb=jnp.asarray(lrgb, jnp.float32),
      light_intensity=jnp.asarray(1.0, jnp.float32),
      ambient=jnp.asarray(np.clip(ambient, 0.0, 1.0), jnp.float32),
      background=jnp.zeros(3, jnp.float32),
      pattern_geom=jnp.asarray(pg, jnp.int32),
      pattern_id=jnp.zeros(2, jnp.int32),
      pattern_rgb_a=jnp.asarray(base, jnp.float32),
      pattern_rgb_b=jnp.asarray(0.6 * base, jnp.float32),
      pattern_scale=jnp.full(2, 0.1, jnp.float32),
      znear=jnp.asarray(vis.map.znear * extent, jnp.float32),
      zfar=jnp.asarray(vis.map.zfar * extent, jnp.float32),
  )


def with_model_colors(params: RenderParams, mjx_model) -> RenderParams:
  """params with geom_rgb / geom_visible re-read from a (possibly per-env) mjx.Model's
  geom_rgba (material rgba where the geom rgba is MuJoCo's default), jit/vmap-able. Use it
  when the env writes per-episode colours into ``mjx_model.geom_rgba``."""
  rgba = jnp.asarray(mjx_model.geom_rgba, jnp.float32)
  matid = jnp.asarray(mjx_model.geom_matid, jnp.int32)
  mat = jnp.asarray(mjx_model.mat_rgba, jnp.float32).reshape(-1, 4)
  default = jnp.all(jnp.abs(rgba - jnp.array([0.5, 0.5, 0.5, 1.0])) < 1e-6, axis=-1)
  if mat.shape[0] > 0:
    use = (matid >= 0) & default
    rgba = jnp.where(use[:, None], mat[jnp.clip(matid, 0, mat.shape[0] - 1)], rgba)
  return params.replace(geom_rgb=rgba[:, :3], geom_visible=rgba[:, 3] > 0.0)


def camera_matrices(mjx_model, mjx_data, cam_ids, height: int, width: int):
  """Intrinsics K [C,3,3] and world-from-camera pose [C,4,4] (OpenCV axes), float32.

  MuJoCo's camera frame (cam_xmat columns: x right, y up, looking along -z) is turned into
  OpenCV's (x right, y down, z forward) by flipping the y and z axes.
  """
  cam = jnp.asarray(cam_ids, jnp.int32)
  fovy = jnp.asarray(mjx_model.cam_fovy, jnp.float32)[cam]
  f = 0.5 * height / jnp.tan(0.5 * jnp.deg2rad(fovy))
  zeros, ones = jnp.zeros_like(f), jnp.ones_like(f)
  cx = jnp.full_like(f, 0.5 * width)
  cy = jnp.full_like(f, 0.5 * height)
  K = jnp.stack([jnp.stack([f, zeros, cx], -1), jnp.stack([zeros, f, cy], -1),
                 jnp.stack([zeros, zeros, ones], -1)], -2)
  rot = jnp.asarray(mjx_data.cam_xmat, jnp.float32)[cam].reshape(-1, 3, 3)
  rot = rot * jnp.array([1.0, -1.0, -1.0], jnp.float32)  # flip columns y, z
  pos = jnp.asarray(mjx_data.cam_xpos, jnp.float32)[cam]
  pose = jnp.zeros((cam.shape[0], 4, 4), jnp.float32)
  pose = pose.at[:, :3, :3].set(rot).at[:, :3, 3].set(pos).at[:, 3, 3].set(1.0)
  return K, pose


def camera_rays(K, pose, height: int, width: int):
  """World rays through pixel centres: origins [C,1,3] (one per camera), unit directions
  [C,H*W,3], and the ray length per unit z-depth [C,H*W] (= |K^-1 [u, v, 1]|)."""
  v, u = jnp.meshgrid(jnp.arange(height, dtype=jnp.float32) + 0.5,
                      jnp.arange(width, dtype=jnp.float32) + 0.5, indexing="ij")
  u, v = u.reshape(-1), v.reshape(-1)
  x = (u[None] - K[:, 0, 2:3]) / K[:, 0, 0:1]
  y = (v[None] - K[:, 1, 2:3]) / K[:, 1, 1:2]
  d_cam = jnp.stack([x, y, jnp.ones_like(x)], -1)  # [C,N,3]
  scale = jnp.linalg.norm(d_cam, axis=-1)
  d_cam = d_cam / scale[..., None]
  rot = pose[:, None, :3, :3]  # [C,1,3,3]; explicit sums (no tiny batched dots on GPU)
  d_world = sum(rot[..., j] * d_cam[..., j:j + 1] for j in range(3))
  return pose[:, None, :3, 3], d_world, scale


def _static_geoms(mjx_model):
  """Host-side (static) geom selection: {type: (global ids, index into the visible list)},
  the visible ids, and the number of index bits for key packing."""
  gtype = np.asarray(mjx_model.geom_type)
  group = np.asarray(mjx_model.geom_group)
  ok = (group < 3) & np.isin(gtype, rg.SUPPORTED_TYPES)
  vis_ids = np.nonzero(ok)[0].astype(np.int32)
  by_type = {}
  for t in rg.SUPPORTED_TYPES:
    sel = np.nonzero(gtype[vis_ids] == t)[0]
    if sel.size:
      by_type[t] = (vis_ids[sel], sel.astype(np.int32))
  bits = max(1, int(max(len(vis_ids) - 1, 1)).bit_length())
  return by_type, vis_ids, bits


def _nearest_key(o, d, tmin, geoms, bits):
  """Packed (distance, visible index) of the nearest hit per ray, INT_MAX for none.

  o, d: world ray origins and unit directions [..., 3], broadcastable against each other
  (e.g. o [C,1,3] per camera, d [C,R,3] per ray: the origin's local transform is then done
  once per camera and geom); tmin [...] (the rays' shape). geoms: list of
  (type, pos [G,3], rot [G,3,3], size [G,3], visible [G] bool, vis_index [G] int32).
  Returns int32 [...] keys (the broadcast shape of o[..., 0], d[..., 0], tmin).
  """
  low = np.int32((1 << bits) - 1)
  shape = jnp.broadcast_shapes(o.shape[:-1], d.shape[:-1], tmin.shape)
  key = jnp.full(shape, _INT_MAX, jnp.int32)
  for gtype, pos, rot, size, visible, vidx in geoms:
    rel = [o[..., j, None] - pos[:, j] for j in range(3)]  # [..., G] each
    dw = [d[..., j, None] for j in range(3)]
    ol = tuple(sum(rot[:, j, k] * rel[j] for j in range(3)) for k in range(3))
    dl = tuple(sum(rot[:, j, k] * dw[j] for j in range(3)) for k in range(3))
    sz = tuple(size[:, k] for k in range(3))
    t = rg.HIT_FNS[gtype](ol, dl, sz, tmin[..., None])
    hit = visible & (t < rg.INF)
    bitsval = jax.lax.bitcast_convert_type(t.astype(jnp.float32), jnp.int32)
    k = jnp.where(hit, (bitsval & ~low) | vidx, _INT_MAX)
    key = jnp.minimum(key, jnp.min(k, axis=-1))
  return key


def _decode(key, bits):
  low = np.int32((1 << bits) - 1)
  hit = key < _INT_MAX
  t = jax.lax.bitcast_convert_type(key & ~low, jnp.float32)
  return hit, jnp.where(hit, t, rg.INF), jnp.where(hit, key & low, 0)


def _shade(o, d, hit, t, gid, model_geom, params, shadow_fn):
  """Colour [...,3] float32 of each ray's hit (background where hit is False).

  o [...,3] (broadcastable), d [...,3], hit / t / gid [...] for rays of shape [...]."""
  gtype_all, pos_all, rot_all, size_all = model_geom
  g = jnp.maximum(gid, 0)
  gt, pos, rot, size = gtype_all[g], pos_all[g], rot_all[g], size_all[g]
  tt = jnp.where(hit, t, 0.0)
  pw = o + tt[..., None] * d
  rel = pw - pos
  pl = sum(rot[..., j, :] * rel[..., j, None] for j in range(3))  # R^T (p - x)
  nl = rg.local_normal(gt, tuple(pl[..., k] for k in range(3)),
                       tuple(size[..., k] for k in range(3)))
  n = sum(rot[..., :, j] * nl[j][..., None] for j in range(3))  # R n_local
  n = jnp.where(jnp.sum(n * d, -1, keepdims=True) > 0.0, -n, n)
  albedo = params.geom_rgb[g]
  for j in range(params.pattern_geom.shape[0]):
    s = params.pattern_scale[j]
    cu, cv = jnp.floor(pl[..., 0] / s), jnp.floor(pl[..., 1] / s)
    odd = jnp.where(params.pattern_id[j] == PATTERN_CHECKER, cu + cv, cu)
    odd = jnp.mod(odd, 2.0) > 0.5
    col = jnp.where(odd[..., None], params.pattern_rgb_b[j], params.pattern_rgb_a[j])
    use = (gid == params.pattern_geom[j]) & (params.pattern_id[j] != PATTERN_PLAIN)
    albedo = jnp.where(use[..., None], col, albedo)
  to_light = -params.light_dir / jnp.linalg.norm(params.light_dir)
  lambert = jnp.maximum(jnp.sum(n * to_light, -1), 0.0)
  if shadow_fn is not None:
    lit = ~shadow_fn(pw + _SHADOW_EPS * n, to_light)
    lambert = lambert * lit.astype(jnp.float32)
  light = params.ambient + params.light_intensity * params.light_rgb * lambert[..., None]
  rgb = albedo * light
  return jnp.where(hit[..., None], rgb, params.background)


def render(mjx_model, mjx_data, params: RenderParams, cam_ids: Sequence[int], height: int,
           width: int, *, shadows: bool = False, ray_chunk: int | None = None):
  """Renders cameras ``cam_ids`` of one scene.

  Returns dict(rgb uint8 [C,H,W,3], seg int32 [C,H,W] geom id or -1, depth float32 [C,H,W]).
  height, width, shadows, ray_chunk (pixels per camera per lax.map step, None = all at
  once) are static; cam_ids may be static or an int array. vmap over (mjx_data, params) (and
  mjx_model, if its geom_size is per env) for batches of envs.
  """
  by_type, vis_ids, bits = _static_geoms(mjx_model)
  gpos = jnp.asarray(mjx_data.geom_xpos, jnp.float32)
  grot = jnp.asarray(mjx_data.geom_xmat, jnp.float32).reshape(-1, 3, 3)
  gsize = jnp.asarray(mjx_model.geom_size, jnp.float32)
  geoms = [(t, gpos[ids], grot[ids], gsize[ids], params.geom_visible[ids], jnp.asarray(vidx))
           for t, (ids, vidx) in by_type.items()]
  model_geom = (jnp.asarray(np.asarray(mjx_model.geom_type), jnp.int32), gpos, grot, gsize)
  vis_ids_j = jnp.asarray(vis_ids)

  K, pose = camera_matrices(mjx_model, mjx_data, cam_ids, height, width)
  o, d, scale = camera_rays(K, pose, height, width)  # [C,1,3], [C,N,3], [C,N]
  C, N = scale.shape

  def shadow_fn(so, sd):
    tmin = jnp.full(so.shape[:-1], _SHADOW_EPS, jnp.float32)
    return _nearest_key(so, sd, tmin, geoms, bits) < _INT_MAX

  def trace(rays):
    rd, rs = rays  # [C,n,3], [C,n]
    key = _nearest_key(o, rd, params.znear * rs, geoms, bits)
    hit, t, vidx = _decode(key, bits)
    hit = hit & (t <= params.zfar * rs)
    gid = jnp.where(hit, vis_ids_j[vidx], -1)
    rgb = _shade(o, rd, hit, t, gid, model_geom, params, shadow_fn if shadows else None)
    depth = jnp.where(hit, t / rs, params.zfar)
    return rgb, gid, depth

  if ray_chunk is None or ray_chunk >= N:
    rgb, seg, depth = trace((d, scale))
  else:
    nc = -(-N // ray_chunk)
    pad = nc * ray_chunk - N
    dp = jnp.concatenate([d, jnp.repeat(d[:, :1], pad, 1)], 1)
    sp = jnp.concatenate([scale, jnp.repeat(scale[:, :1], pad, 1)], 1)
    chunks = (jnp.moveaxis(dp.reshape(C, nc, ray_chunk, 3), 1, 0),
              jnp.moveaxis(sp.reshape(C, nc, ray_chunk), 1, 0))
    outs = jax.lax.map(trace, chunks)  # each [nc, C, ray_chunk, ...]
    rgb, seg, depth = (jnp.moveaxis(x, 0, 1).reshape((C, nc * ray_chunk) + x.shape[3:])[:, :N]
                       for x in outs)
  rgb8 = jnp.round(jnp.clip(rgb, 0.0, 1.0) * 255.0).astype(jnp.uint8)
  return dict(rgb=rgb8.reshape(C, height, width, 3),
              seg=seg.reshape(C, height, width).astype(jnp.int32),
              depth=depth.reshape(C, height, width).astype(jnp.float32))
