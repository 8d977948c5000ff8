"""Analytic ray-primitive intersection and surface normals, in each geom's local frame.

Everything here is elementwise over broadcastable arrays so that XLA can fuse a whole
``[rays, geoms]`` intersection test with the ``min`` over geoms that follows it (nothing of
size rays x geoms needs to reach memory). Vectors are passed as tuples of three arrays
``(x, y, z)`` rather than ``[..., 3]`` arrays for the same reason.

Conventions (MuJoCo's, see the MJCF reference for ``geom/size``):
  plane      size (hx, hy, -): the local z = 0 plane, seen from +z only; hx or hy <= 0 means
             unbounded in that direction (MuJoCo draws those as "infinite").
  sphere     size (r, -, -)
  capsule    size (r, h, -): a cylinder of half-length h along local z with hemispherical caps.
  ellipsoid  size (a, b, c): semi-axes.
  cylinder   size (r, h, -): half-length h along local z, flat caps.
  box        size (hx, hy, hz): half-sizes.
Ray directions are unit vectors, so the ray parameter ``t`` is a distance in metres. A hit
counts when ``t > tmin``; only the entry point of a surface is reported (a camera inside a
geom does not see it, like back-face culling).
"""

from __future__ import annotations

import jax.numpy as jnp

PLANE, HFIELD, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX, MESH = range(8)
SUPPORTED_TYPES = (PLANE, SPHERE, CAPSULE, ELLIPSOID, CYLINDER, BOX)

INF = jnp.float32(jnp.inf)
_TINY = 1e-12


def _dot(a, b):
  return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _nearest_root(b, c, a, tmin):
  """Smaller root of a t^2 + 2 b t + c = 0 if it exceeds tmin, else inf. a > 0."""
  disc = b * b - a * c
  t = (-b - jnp.sqrt(jnp.maximum(disc, 0.0))) / a
  return jnp.where((disc >= 0.0) & (t > tmin), t, INF)


def hit_plane(o, d, size, tmin):
  """Plane z = 0 (front side), bounded by size[0], size[1] when positive. Returns t."""
  dz = jnp.where(jnp.abs(d[2]) < _TINY, -_TINY, d[2])
  t = -o[2] / dz
  x = o[0] + t * d[0]
  y = o[1] + t * d[1]
  inside = ((size[0] <= 0.0) | (jnp.abs(x) <= size[0])) & (
      (size[1] <= 0.0) | (jnp.abs(y) <= size[1]))
  ok = (d[2] < 0.0) & (o[2] > 0.0) & (t > tmin) & inside
  return jnp.where(ok, t, INF)


def hit_sphere(o, d, size, tmin):
  r = size[0]
  return _nearest_root(_dot(o, d), _dot(o, o) - r * r, 1.0, tmin)


def hit_ellipsoid(o, d, size, tmin):
  os_ = tuple(o[k] / size[k] for k in range(3))
  ds_ = tuple(d[k] / size[k] for k in range(3))
  return _nearest_root(_dot(os_, ds_), _dot(os_, os_) - 1.0, _dot(ds_, ds_), tmin)


def _hit_tube(o, d, r, h, tmin):
  """Side of the cylinder x^2 + y^2 = r^2, |z| <= h."""
  a = jnp.maximum(d[0] * d[0] + d[1] * d[1], _TINY)
  b = o[0] * d[0] + o[1] * d[1]
  c = o[0] * o[0] + o[1] * o[1] - r * r
  t = _nearest_root(b, c, a, tmin)
  z = o[2] + t * d[2]
  return jnp.where(jnp.abs(z) <= h, t, INF)


def hit_capsule(o, d, size, tmin):
  r, h = size[0], size[1]
  t = _hit_tube(o, d, r, h, tmin)
  for s in (1.0, -1.0):
    oc = (o[0], o[1], o[2] - s * h)
    t = jnp.minimum(t, _nearest_root(_dot(oc, d), _dot(oc, oc) - r * r, 1.0, tmin))
  return t


def hit_cylinder(o, d, size, tmin):
  r, h = size[0], size[1]
  t = _hit_tube(o, d, r, h, tmin)
  dz = jnp.where(jnp.abs(d[2]) < _TINY, _TINY, d[2])
  for s in (1.0, -1.0):
    tc = (s * h - o[2]) / dz
    x = o[0] + tc * d[0]
    y = o[1] + tc * d[1]
    ok = (tc > tmin) & (x * x + y * y <= r * r)
    t = jnp.minimum(t, jnp.where(ok, tc, INF))
  return t


def hit_box(o, d, size, tmin):
  tnear, tfar = -INF, INF
  for k in range(3):
    dk = jnp.where(jnp.abs(d[k]) < _TINY, _TINY, d[k])
    t1 = (-size[k] - o[k]) / dk
    t2 = (size[k] - o[k]) / dk
    tnear = jnp.maximum(tnear, jnp.minimum(t1, t2))
    tfar = jnp.minimum(tfar, jnp.maximum(t1, t2))
  return jnp.where((tnear <= tfar) & (tnear > tmin), tnear, INF)


HIT_FNS = {
    PLANE: hit_plane,
    SPHERE: hit_sphere,
    CAPSULE: hit_capsule,
    ELLIPSOID: hit_ellipsoid,
    CYLINDER: hit_cylinder,
    BOX: hit_box,
}


def _normalize(v):
  n = jnp.sqrt(jnp.maximum(_dot(v, v), _TINY))
  return tuple(c / n for c in v)


def local_normal(gtype, p, size):
  """Outward unit normal at local hit point p for geom type ids `gtype` (an int array).

  All arguments broadcast elementwise (typically shape [rays]); returns a tuple of 3 arrays.
  """
  zero = jnp.zeros_like(p[0])
  one = jnp.ones_like(p[0])
  sz = size
  n_plane = (zero, zero, one)
  n_sphere = p
  n_ell = tuple(p[k] / (sz[k] * sz[k]) for k in range(3))
  zc = jnp.clip(p[2], -sz[1], sz[1])
  n_caps = (p[0], p[1], p[2] - zc)
  rho = jnp.sqrt(p[0] * p[0] + p[1] * p[1])
  on_cap = (sz[1] - jnp.abs(p[2])) < (sz[0] - rho)
  n_cyl = (jnp.where(on_cap, zero, p[0]), jnp.where(on_cap, zero, p[1]),
           jnp.where(on_cap, jnp.sign(p[2]), zero))
  rel = [jnp.abs(p[k]) / jnp.maximum(sz[k], _TINY) for k in range(3)]
  ax0 = (rel[0] >= rel[1]) & (rel[0] >= rel[2])
  ax1 = (~ax0) & (rel[1] >= rel[2])
  ax2 = ~(ax0 | ax1)
  n_box = tuple(jnp.where(ax, jnp.sign(p[k]), zero) for k, ax in enumerate((ax0, ax1, ax2)))
  out = []
  for k in range(3):
    v = jnp.where(gtype == PLANE, n_plane[k], zero)
    for t, nk in ((SPHERE, n_sphere[k]), (CAPSULE, n_caps[k]), (ELLIPSOID, n_ell[k]),
                  (CYLINDER, n_cyl[k]), (BOX, n_box[k])):
      v = jnp.where(gtype == t, nk, v)
    out.append(v)
  return _normalize(tuple(out))
