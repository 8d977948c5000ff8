"""posa_jax.sim.render against MuJoCo's own OpenGL renderer (segmentation and depth buffers).

The reference images come from ``mujoco.Renderer`` with ``MUJOCO_GL=osmesa`` (or egl), sites
hidden and multisampling off (one sample per pixel centre, like our rays). If mujoco was
already imported in this process with an unusable GL backend, the reference is rendered in a
subprocess (this file run as a script) from the model saved as .mjb.
"""

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")

import copy  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402

import posa_jax  # noqa: E402,F401
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from mujoco import mjx  # noqa: E402

from posa_jax.sim import render as R  # noqa: E402

H, W = 40, 48
STATIC = ("cam_ids", "height", "width", "shadows", "ray_chunk")

PRIMITIVES = """
<mujoco>
  <visual><quality offsamples="0"/></visual>
  <default><geom contype="0" conaffinity="0"/></default>
  <asset><material name="blue" rgba="0.1 0.3 0.9 1"/></asset>
  <worldbody>
    <light dir="0.3 0.2 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.1" rgba="0.6 0.6 0.6 1"/>
    <geom name="table" type="plane" pos="0 0 0.3" size="0.4 0.3 0.01" rgba="0.7 0.5 0.3 1"/>
    <geom name="box" type="box" pos="-0.2 0.1 0.36" size="0.05 0.04 0.06" euler="0 0 30"
          material="blue"/>
    <geom name="sphere" type="sphere" pos="0.0 0.1 0.35" size="0.05" rgba="0.9 0.1 0.1 1"/>
    <geom name="capsule" type="capsule" pos="0.2 0.1 0.35" size="0.03 0.06" euler="90 0 20"
          rgba="0.1 0.9 0.1 1"/>
    <geom name="cyl" type="cylinder" pos="-0.2 -0.12 0.36" size="0.04 0.06"
          rgba="0.9 0.9 0.1 1"/>
    <geom name="ell" type="ellipsoid" pos="0.0 -0.12 0.35" size="0.07 0.04 0.05" euler="0 0 45"
          rgba="0.9 0.1 0.9 1"/>
    <geom name="cyl2" type="cylinder" pos="0.2 -0.12 0.34" size="0.05 0.04" euler="70 10 0"
          rgba="0.1 0.9 0.9 1"/>
    <geom name="hidden" type="sphere" pos="0.1 0 0.4" size="0.05" rgba="1 1 1 0"/>
    <geom name="collision_only" type="sphere" pos="-0.1 0 0.4" size="0.05" group="3"/>
    <site name="marker" pos="0 0 0.5" size="0.05"/>
    <camera name="head" pos="0 -0.9 1.0" xyaxes="1 0 0 0 0.7 0.7" fovy="45"/>
    <body name="hand" pos="0.05 -0.2 0.75" euler="10 -15 5">
      <joint type="free"/>
      <geom type="box" size="0.02 0.02 0.02" rgba="0.3 0.3 0.3 1" pos="0 0 0.05"/>
      <camera name="wrist" fovy="70"/>
    </body>
  </worldbody>
</mujoco>
"""


# ---------------------------------------------------------------- MuJoCo reference renders


def _reference_inproc(m, d, cams, h, w):
  """seg [C,H,W] int32 geom id or -1, depth [C,H,W] float32, from mujoco.Renderer."""
  opt = mujoco.MjvOption()
  opt.sitegroup[:] = 0
  m = copy.copy(m)  # the model may be a shared cached one: leave it untouched
  m.vis.quality.offsamples = 0
  segs, depths = [], []
  with mujoco.Renderer(m, h, w) as r:
    for c in cams:
      r.enable_segmentation_rendering()
      r.update_scene(d, camera=int(c), scene_option=opt)
      s = r.render()
      segs.append(np.where(s[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), s[..., 0], -1))
      r.disable_segmentation_rendering()
      r.enable_depth_rendering()
      r.update_scene(d, camera=int(c), scene_option=opt)
      depths.append(r.render().copy())
      r.disable_depth_rendering()
  return np.stack(segs).astype(np.int32), np.stack(depths).astype(np.float32)


def _headless_gl_in_process():
  """Whether mujoco was imported with an offscreen GL backend (it picks one at import)."""
  try:
    from mujoco.rendering.classic import gl_context
    return getattr(gl_context, "_MUJOCO_GL", None) in ("egl", "osmesa")
  except ImportError:
    return False


def mujoco_reference(m, d, cams, h, w):
  if _headless_gl_in_process():
    return _reference_inproc(m, d, cams, h, w)
  else:  # GLFW would abort the process on a headless machine: render in a subprocess
    with tempfile.TemporaryDirectory() as tmp:
      mujoco.mj_saveModel(m, os.path.join(tmp, "m.mjb"), None)
      np.savez(os.path.join(tmp, "in.npz"), qpos=d.qpos, cams=np.asarray(cams), hw=(h, w))
      gl = os.environ.get("MUJOCO_GL", "")
      gl = gl if gl in ("egl", "osmesa") else "osmesa"
      root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
      env = dict(os.environ, MUJOCO_GL=gl,
                 PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]))
      subprocess.run([sys.executable, __file__, tmp], check=True, env=env, timeout=300)
      out = np.load(os.path.join(tmp, "out.npz"))
      return out["seg"], out["depth"]


# ---------------------------------------------------------------- fixtures


class Scene:
  def __init__(self, m, d, cams):
    self.m, self.d, self.cams = m, d, tuple(int(c) for c in cams)
    self.mx = mjx.put_model(m)
    self.dx = mjx.put_data(m, d)
    self.params = R.default_params(m)


@pytest.fixture(scope="module")
def render_fn():
  return jax.jit(R.render, static_argnames=STATIC)


@pytest.fixture(scope="module")
def prim():
  m = mujoco.MjModel.from_xml_string(PRIMITIVES)
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)
  return Scene(m, d, (0, 1))


@pytest.fixture(scope="module")
def prim_out(prim, render_fn):
  return jax.device_get(render_fn(prim.mx, prim.dx, prim.params, cam_ids=prim.cams,
                                  height=H, width=W))


@pytest.fixture(scope="module")
def world():
  assets = pytest.importorskip("posa_jax.sim.assets")
  m = assets.load_model()
  d = mujoco.MjData(m)
  mujoco.mj_resetDataKeyframe(m, d, 0)
  ids = assets.model_ids(m)
  cx, cy = assets.WORKSPACE_CENTER
  offsets = [(0, 0), (-0.1, 0.15), (0.1, -0.15), (-0.12, -0.12), (0.12, 0.15)]
  for k, q in enumerate(ids.obj_qpos[:len(offsets)]):
    d.qpos[q:q + 3] = [cx + offsets[k][0], cy + offsets[k][1], 0.03]
  mujoco.mj_forward(m, d)
  scene = Scene(m, d, ids.cam)
  scene.obj_geoms = set(ids.obj_box_geom.tolist()) | set(ids.obj_cap_geom.tolist())
  return scene


# ---------------------------------------------------------------- tests


def _names(m, ids):
  return {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, int(i)) for i in ids if i >= 0}


def test_primitive_scene_matches_mujoco(prim, prim_out):
  ref_seg, ref_depth = mujoco_reference(prim.m, prim.d, prim.cams, H, W)
  for c in range(len(prim.cams)):
    seg = prim_out["seg"][c]
    agree = float(np.mean(seg == ref_seg[c]))
    assert agree >= 0.95, (c, agree)
    same = (seg == ref_seg[c]) & (seg >= 0)
    err = np.abs(prim_out["depth"][c] - ref_depth[c])[same]
    assert np.median(err) < 1e-3 and np.percentile(err, 95) < 5e-3, (c, np.percentile(err, 95))
  seen = _names(prim.m, np.unique(prim_out["seg"][0]))
  assert {"floor", "table", "box", "sphere", "capsule", "cyl", "ell", "cyl2"} <= seen, seen
  assert not {"hidden", "collision_only"} & seen
  assert prim_out["rgb"].shape == (2, H, W, 3) and prim_out["rgb"].dtype == np.uint8
  assert prim_out["seg"].dtype == np.int32 and prim_out["depth"].dtype == np.float32


def test_world_scene_matches_mujoco(world, render_fn):
  out = jax.device_get(render_fn(world.mx, world.dx, world.params, cam_ids=world.cams,
                                 height=H, width=W))
  ref_seg, _ = mujoco_reference(world.m, world.d, world.cams, H, W)
  for c in range(len(world.cams)):
    agree = float(np.mean(out["seg"][c] == ref_seg[c]))
    assert agree >= 0.95, (c, agree)
  assert world.obj_geoms & set(np.unique(out["seg"][0]).tolist()), "no object in head view"


def test_camera_matrices_convention(prim):
  K, pose = jax.device_get(R.camera_matrices(prim.mx, prim.dx, prim.cams, H, W))
  for c, cam in enumerate(prim.cams):
    f = 0.5 * H / np.tan(np.deg2rad(prim.m.cam_fovy[cam]) / 2)
    np.testing.assert_allclose(K[c], [[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]], rtol=1e-5)
    rot = pose[c, :3, :3]
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-5)
    xmat = prim.d.cam_xmat[cam].reshape(3, 3)
    np.testing.assert_allclose(rot[:, 2], -xmat[:, 2], atol=1e-5)  # forward = MuJoCo -z
    np.testing.assert_allclose(rot[:, 1], -xmat[:, 1], atol=1e-5)  # down = MuJoCo -y
    np.testing.assert_allclose(pose[c, :3, 3], prim.d.cam_xpos[cam], atol=1e-6)


def _project(K, pose, p):
  pc = pose[:3, :3].T @ (p - pose[:3, 3])
  uv = (K @ pc)[:2] / pc[2]
  return uv, pc[2]


@pytest.mark.parametrize("scene_name", ["prim", "world"])
def test_projection_lands_on_geom(scene_name, request, render_fn):
  """Projecting a convex geom's centre with (K, pose) hits that geom in the segmentation."""
  sc = request.getfixturevalue(scene_name)
  out = jax.device_get(render_fn(sc.mx, sc.dx, sc.params, cam_ids=sc.cams, height=H, width=W))
  K, pose = jax.device_get(R.camera_matrices(sc.mx, sc.dx, sc.cams, H, W))
  checked = 0
  for c in range(len(sc.cams)):
    seg = out["seg"][c]
    for g in range(sc.m.ngeom):
      if sc.m.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE or (seg == g).sum() < 12:
        continue
      uv, z = _project(K[c], pose[c], sc.d.geom_xpos[g])
      i, j = int(np.floor(uv[1])), int(np.floor(uv[0]))
      if z <= 0 or not (0 <= i < H and 0 <= j < W):
        continue
      # centre occluded by something in front of the geom: skip (checked via depth)
      if out["depth"][c, i, j] < z - 0.5 * float(np.max(sc.m.geom_size[g])) - 1e-3 and \
          seg[i, j] != g:
        continue
      assert seg[i, j] == g, (scene_name, c, g, seg[i, j], uv)
      checked += 1
  assert checked >= 4, checked
  try:  # the same convention as the anchor code, if it is present
    from posa_jax import anchors
  except ImportError:
    return
  g = int(np.argmax(np.bincount(out["seg"][0][out["seg"][0] >= 2].ravel()))) if \
      np.any(out["seg"][0] >= 2) else None
  if g is not None:
    uv_a, _, valid = anchors.project_points(jnp.asarray(sc.d.geom_xpos[g]), K[0], pose[0], (H, W))
    uv_o, _ = _project(K[0], pose[0], sc.d.geom_xpos[g])
    np.testing.assert_allclose(np.asarray(uv_a), uv_o, atol=1e-3)


def test_patterns_lighting_shadows_change_rgb_not_seg(prim, prim_out, render_fn):
  p = prim.params
  table = int(p.pattern_geom[0])
  floor = int(p.pattern_geom[1])
  assert _names(prim.m, [table, floor]) == {"table", "floor"}
  q = p.replace(
      pattern_id=jnp.array([R.PATTERN_CHECKER, R.PATTERN_STRIPES], jnp.int32),
      pattern_rgb_a=jnp.array([[1.0, 1.0, 1.0], [0.0, 0.0, 1.0]], jnp.float32),
      pattern_rgb_b=jnp.array([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0]], jnp.float32),
      pattern_scale=jnp.array([0.05, 0.1], jnp.float32),
      light_dir=jnp.array([-0.5, 0.3, -0.6], jnp.float32),
      light_rgb=jnp.array([1.0, 0.6, 0.3], jnp.float32),
      light_intensity=jnp.asarray(1.3, jnp.float32),
      ambient=jnp.array([0.1, 0.1, 0.2], jnp.float32))
  out = jax.device_get(render_fn(prim.mx, prim.dx, q, cam_ids=prim.cams, height=H, width=W))
  np.testing.assert_array_equal(out["seg"], prim_out["seg"])
  np.testing.assert_array_equal(out["depth"], prim_out["depth"])
  assert np.mean(np.abs(out["rgb"].astype(int) - prim_out["rgb"].astype(int))) > 10
  tab = out["rgb"][0][prim_out["seg"][0] == table].astype(int)
  # checker of white / black under a warm light: both dark and bright table pixels
  assert tab.sum(-1).min() < 120 and tab.sum(-1).max() > 400
  # the red sphere stays red-dominant under the warm light
  sph = mujoco.mj_name2id(prim.m, mujoco.mjtObj.mjOBJ_GEOM, "sphere")
  srgb = out["rgb"][0][prim_out["seg"][0] == sph].astype(int).mean(0)
  assert srgb[0] > srgb[1] + 30 and srgb[0] > srgb[2] + 30
  sh = jax.device_get(render_fn(prim.mx, prim.dx, p, cam_ids=prim.cams, height=H, width=W,
                                shadows=True))
  np.testing.assert_array_equal(sh["seg"], prim_out["seg"])
  darker = (sh["rgb"].astype(int).sum(-1) < prim_out["rgb"].astype(int).sum(-1) - 30)
  assert darker[0][prim_out["seg"][0] == table].mean() > 0.01  # shadows on the table
  assert not np.any(sh["rgb"].astype(int).sum(-1) > prim_out["rgb"].astype(int).sum(-1))


def test_lambert_shading_values(prim, prim_out, render_fn):
  """Table (normal +z): colour = albedo * (ambient + intensity * light * max(0, n.l))."""
  table = int(prim.params.pattern_geom[0])
  albedo = np.asarray(prim.params.geom_rgb[table])
  amb = np.array([0.2, 0.1, 0.05], np.float32)
  lrgb = np.array([0.5, 0.6, 0.7], np.float32)
  mask = prim_out["seg"][0] == table
  for ldir, cos in (([0.0, 0.0, -1.0], 1.0), ([0.0, 0.6, -0.8], 0.8), ([0.0, 0.0, 1.0], 0.0)):
    q = prim.params.replace(light_dir=jnp.asarray(ldir, jnp.float32),
                            light_rgb=jnp.asarray(lrgb), ambient=jnp.asarray(amb),
                            light_intensity=jnp.asarray(0.9, jnp.float32))
    out = jax.device_get(render_fn(prim.mx, prim.dx, q, cam_ids=prim.cams, height=H, width=W))
    want = np.round(np.clip(albedo * (amb + 0.9 * lrgb * cos), 0, 1) * 255)
    got = out["rgb"][0][mask].astype(np.float32)
    assert np.abs(got - want).max() <= 1.0, (ldir, got.mean(0), want)


def test_visibility_params_hide_geoms(prim, prim_out, render_fn):
  sph = mujoco.mj_name2id(prim.m, mujoco.mjtObj.mjOBJ_GEOM, "sphere")
  q = prim.params.replace(geom_visible=prim.params.geom_visible.at[sph].set(False))
  out = jax.device_get(render_fn(prim.mx, prim.dx, q, cam_ids=prim.cams, height=H, width=W))
  assert (prim_out["seg"] == sph).sum() > 0 and (out["seg"] == sph).sum() == 0
  # with_model_colors reads colours and alpha from the (mjx) model
  mx2 = prim.mx.replace(geom_rgba=prim.mx.geom_rgba.at[sph].set(jnp.array([0, 1, 0, 0.0])))
  p2 = R.with_model_colors(prim.params, mx2)
  assert not bool(p2.geom_visible[sph])
  np.testing.assert_allclose(np.asarray(R.with_model_colors(prim.params, prim.mx).geom_rgb),
                             np.asarray(prim.params.geom_rgb), atol=1e-6)


def test_jit_vmap_batch_of_two_and_chunking(prim, prim_out, render_fn):
  d2 = mujoco.MjData(prim.m)
  d2.qpos[:3] += [0.1, 0.05, -0.1]  # move the hand (wrist camera)
  mujoco.mj_forward(prim.m, d2)
  dx2 = mjx.put_data(prim.m, d2)
  p2 = prim.params.replace(light_intensity=jnp.asarray(0.3, jnp.float32))
  datas = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), prim.dx, dx2)
  params = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), prim.params, p2)
  fn = jax.jit(jax.vmap(lambda d, p: R.render(prim.mx, d, p, prim.cams, H, W, ray_chunk=1000)))
  out = jax.device_get(fn(datas, params))
  assert out["rgb"].shape == (2, 2, H, W, 3)
  single = jax.device_get(render_fn(prim.mx, dx2, p2, cam_ids=prim.cams, height=H, width=W))
  for b, ref in ((0, prim_out), (1, single)):  # equal up to float rounding of fused ops
    np.testing.assert_array_equal(out["seg"][b], ref["seg"])
    assert np.abs(out["rgb"][b].astype(int) - ref["rgb"].astype(int)).max() <= 1
    np.testing.assert_allclose(out["depth"][b], ref["depth"], atol=1e-4)
  assert not np.array_equal(out["seg"][1, 1], out["seg"][0, 1])  # the wrist camera moved


@pytest.mark.slow
def test_env_observation_matches_mujoco():
  """The env's own observation path (per-episode object shapes written into the mjx.Model,
  scene colours / patterns / light in RenderParams) against MuJoCo on the same model."""
  scene = pytest.importorskip("posa_jax.sim.scene")
  env_mod = pytest.importorskip("posa_jax.sim.env")
  from posa_jax.sim.defaults import sim_config
  cfg = sim_config()
  cfg.image_size = H  # square images
  env = env_mod.GraspEnv(cfg)
  key = scene.seed_key(scene.EVAL_SEEDS[0] + 3)
  sc = scene.sample(key, scene.make_prior("unseen_background", num_slots=cfg.num_slots))
  state = env.reset(jax.random.fold_in(key, 1), sc)
  m = env.model_for(sc)
  cams = tuple(int(c) for c in env.ids.cam)
  out = jax.device_get(R.render(m, state.data, env.render_params(m, sc), cams, H, H))
  mm = copy.copy(env.mj_model)
  for f in ("geom_size", "geom_pos", "geom_quat", "geom_rgba"):
    getattr(mm, f)[:] = np.asarray(getattr(m, f))
  dd = mujoco.MjData(mm)
  dd.qpos[:] = np.asarray(state.data.qpos)
  mujoco.mj_forward(mm, dd)
  ref_seg, _ = mujoco_reference(mm, dd, cams, H, H)
  for c in range(len(cams)):
    agree = float(np.mean(out["seg"][c] == ref_seg[c]))
    assert agree >= 0.95, (c, agree)
  objs = set(env.ids.obj_box_geom.tolist()) | set(env.ids.obj_cap_geom.tolist())
  assert objs & set(np.unique(out["seg"][0]).tolist())


if __name__ == "__main__":  # subprocess reference renderer: python test_render.py DIR
  tmp = sys.argv[1]
  model = mujoco.MjModel.from_binary_path(os.path.join(tmp, "m.mjb"))
  inp = np.load(os.path.join(tmp, "in.npz"))
  data = mujoco.MjData(model)
  data.qpos[:] = inp["qpos"]
  mujoco.mj_forward(model, data)
  s, dep = _reference_inproc(model, data, inp["cams"].tolist(), *inp["hw"].tolist())
  np.savez(os.path.join(tmp, "out.npz"), seg=s, depth=dep)
