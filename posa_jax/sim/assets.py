"""MJCF of the grasp world: a 7-DoF arm, a parallel-jaw gripper, a table, two cameras, object slots.

The model is built as a string (``build_mjcf``) so the number of object slots is a parameter;
``load_model`` compiles and caches it. Everything here is written for this project.

World frame: z up, the table top is the plane z = 0, the arm base stands at the origin and the
workspace (the 5x5 grid, see ``scene.py``) is centred at (0.45, 0) in front of it (+x).

Public names (stable; the renderer and the env look them up):
  geoms    "floor", "table", "base", "link1".."link7", "hand", "left_finger", "right_finger",
           "left_pad", "left_pad2", "right_pad", "right_pad2", and per slot k: "obj{k}_box",
           "obj{k}_cap"
  bodies   "link1".."link7", "hand", "left_finger", "right_finger", "obj{k}"
  joints   "j1".."j7", "left_slide", "right_slide", "obj{k}_free"
  actuators "a1".."a7", "left_grip", "right_grip" (position servos)
  sites    "tcp" (between the fingertips, the point the expert steers)
  cameras  "head" (fixed, looking at the workspace) and "wrist" (on the hand)
  lights   "sun" (directional)
  materials "default", "table_mat" (mjx.ray needs at least one material in the model)

Contacts, chosen for MJX speed (docs/design.md sec 7): object geoms vs the table plane, object geoms
vs the pads, and the pads vs the table. contype/conaffinity bits: objects (1, 0), table (0, 3),
pads (2, 1), everything else (0, 0). Objects do not touch each other (placements never overlap;
a carried target passing through a distractor is not modelled). The pads touching the table
stop a hand that is driven down into it (the expert keeps its TCP at least 1.5 cm up, a learned
policy may not); the pads are the hand's lowest points in a top-down grasp, so the rest of the
hand and the arm stay contact-free. Each finger has two small pad spheres 18 mm apart along the
hand's x axis: one contact point per sphere and object part, and two points per side resist the
object swinging about the closing axis (box pads would cost box-box's 8 contacts, capsule pads
give ill-defined points against parallel capsules). MJX computes every candidate pair's
contacts and hands them all to the solver, touching or not, so the custom numeric
``max_geom_pairs`` keeps the nearest 8 pairs per collision group (pad spheres x 5 slots = 20
pairs per group otherwise); MuJoCo C ignores it. Task worlds (``tasks.py``) may add explicit
box-box ``<pair>``s between slots (``build_mjcf(box_pairs=...)``: a lid on its box); the grasp
world has none.

Object slots: every slot has exactly one box and one capsule (capsule-box, capsule-sphere,
box-sphere, plane-box, plane-capsule are MJX-supported; cylinders and ellipsoids avoided).
Per-episode object shape is set through per-env model fields (see ``objects.py``), so object
geoms carry a non-trivial local pose in the MJCF to keep ``geom_sameframe`` = 0 (MJX then
always applies geom_pos/geom_quat). Unused slots are parked on the table out of both views.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import mujoco
import numpy as np

TIMESTEP = 0.005
ARM_JOINTS = tuple(f"j{i}" for i in range(1, 8))
FINGER_JOINTS = ("left_slide", "right_slide")
FINGER_MAX = 0.045  # m, travel of each finger; opening (pad gap) = left + right in [0, 0.09]
CAMERA_NAMES = ("head", "wrist")
HEAD_CAM_POS = (0.98, 0.0, 0.62)
HEAD_CAM_TARGET = (0.42, 0.0, 0.03)
WORKSPACE_CENTER = (0.45, 0.0)
PARK_X, PARK_Y = -0.6, 1.2  # where unused slots rest on the table, out of both views
DEFAULT_NUM_SLOTS = 5
MAX_GEOM_PAIRS = 8  # MJX broad phase: nearest pairs kept per (type, type) collision group

# Home joint configuration: TCP about 0.25 m above the workspace centre, gripper pointing down.
HOME_QPOS = (0.0, 0.25, 0.0, 1.95, 0.0, 0.94, 0.0)
ARM_RANGE = ((-2.8, 2.8), (-1.8, 1.8), (-2.8, 2.8), (-0.3, 2.9), (-2.8, 2.8), (-2.0, 2.0),
             (-2.9, 2.9))
ARM_KP = (800.0, 800.0, 600.0, 600.0, 300.0, 300.0, 200.0)
GRIP_KP = 300.0


def _look_xyaxes(pos, target) -> str:
    """MuJoCo camera xyaxes for a camera at `pos` looking at `target` with world z up."""
    pos, target = np.asarray(pos, np.float64), np.asarray(target, np.float64)
    fwd = target - pos
    fwd /= np.linalg.norm(fwd)
    x = np.cross(fwd, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(x, fwd)
    return " ".join(f"{v:.6f}" for v in np.concatenate([x, y]))


def _arm_xml() -> str:
    """Kinematic chain base -> link7 -> hand with fingers. Joint axes alternate z, y."""
    r = ARM_RANGE
    jd = 'damping="8" armature="0.1"'
    return f"""
    <geom name="base" type="capsule" size="0.07 0.11" pos="0 0 0.15" rgba="0.25 0.25 0.28 1"/>
    <body name="link1" pos="0 0 0.30" gravcomp="1">
      <inertial pos="0 0 0" mass="2.0" diaginertia="0.01 0.01 0.01"/>
      <joint name="j1" axis="0 0 1" range="{r[0][0]} {r[0][1]}" {jd}/>
      <geom name="link1" type="sphere" size="0.065" rgba="0.9 0.9 0.92 1"/>
      <body name="link2" pos="0 0 0" gravcomp="1">
        <inertial pos="0 0 0.2" mass="2.0" diaginertia="0.03 0.03 0.005"/>
        <joint name="j2" axis="0 1 0" range="{r[1][0]} {r[1][1]}" {jd}/>
        <geom name="link2" type="capsule" fromto="0 0 0.04 0 0 0.36" size="0.05"
              rgba="0.9 0.9 0.92 1"/>
        <body name="link3" pos="0 0 0.40" gravcomp="1">
          <inertial pos="0 0 0" mass="1.5" diaginertia="0.008 0.008 0.008"/>
          <joint name="j3" axis="0 0 1" range="{r[2][0]} {r[2][1]}" {jd}/>
          <geom name="link3" type="sphere" size="0.055" rgba="0.25 0.25 0.28 1"/>
          <body name="link4" pos="0 0 0" gravcomp="1">
            <inertial pos="0 0 0.2" mass="1.5" diaginertia="0.025 0.025 0.004"/>
            <joint name="j4" axis="0 1 0" range="{r[3][0]} {r[3][1]}" {jd}/>
            <geom name="link4" type="capsule" fromto="0 0 0.04 0 0 0.36" size="0.042"
                  rgba="0.9 0.9 0.92 1"/>
            <body name="link5" pos="0 0 0.40" gravcomp="1">
              <inertial pos="0 0 0" mass="1.0" diaginertia="0.004 0.004 0.004"/>
              <joint name="j5" axis="0 0 1" range="{r[4][0]} {r[4][1]}" {jd}/>
              <geom name="link5" type="sphere" size="0.045" rgba="0.25 0.25 0.28 1"/>
              <body name="link6" pos="0 0 0" gravcomp="1">
                <inertial pos="0 0 0.04" mass="0.8" diaginertia="0.003 0.003 0.002"/>
                <joint name="j6" axis="0 1 0" range="{r[5][0]} {r[5][1]}" {jd}/>
                <geom name="link6" type="capsule" fromto="0 0 0.0 0 0 0.07" size="0.038"
                      rgba="0.9 0.9 0.92 1"/>
                <body name="link7" pos="0 0 0.08" gravcomp="1">
                  <inertial pos="0 0 0.02" mass="0.5" diaginertia="0.001 0.001 0.001"/>
                  <joint name="j7" axis="0 0 1" range="{r[6][0]} {r[6][1]}" {jd}/>
                  <geom name="link7" type="box" size="0.035 0.035 0.02" pos="0 0 0.02"
                        rgba="0.25 0.25 0.28 1"/>
                  <body name="hand" pos="0 0 0.075" gravcomp="1">
                    <inertial pos="0 0 0" mass="0.6" diaginertia="0.002 0.001 0.002"/>
                    <geom name="hand" type="box" size="0.02 0.07 0.015"
                          rgba="0.85 0.85 0.88 1"/>
                    <site name="tcp" pos="0 0 0.06" size="0.006" rgba="1 0 0 0.5"/>
                    <camera name="wrist" pos="-0.075 0 0.0" xyaxes="0 1 0 0.848 0 -0.53"
                            fovy="75"/>
                    <body name="left_finger" pos="0 0 0.015" gravcomp="1">
                      <inertial pos="0 0.01 0.03" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>
                      <joint name="left_slide" type="slide" axis="0 1 0"
                             range="0 {FINGER_MAX}" damping="20" armature="0.05"/>
                      <geom name="left_finger" type="box" size="0.009 0.005 0.025"
                            pos="0 0.011 0.028" rgba="0.2 0.2 0.22 1"/>
                      <geom name="left_pad" type="sphere" size="0.007" pos="-0.009 0.007 0.045"
                            rgba="0.1 0.1 0.1 1" contype="2" conaffinity="1"
                            friction="1.5 0.01 0.001"/>
                      <geom name="left_pad2" type="sphere" size="0.007" pos="0.009 0.007 0.045"
                            rgba="0.1 0.1 0.1 1" contype="2" conaffinity="1"
                            friction="1.5 0.01 0.001"/>
                    </body>
                    <body name="right_finger" pos="0 0 0.015" gravcomp="1">
                      <inertial pos="0 -0.01 0.03" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>
                      <joint name="right_slide" type="slide" axis="0 -1 0"
                             range="0 {FINGER_MAX}" damping="20" armature="0.05"/>
                      <geom name="right_finger" type="box" size="0.009 0.005 0.025"
                            pos="0 -0.011 0.028" rgba="0.2 0.2 0.22 1"/>
                      <geom name="right_pad" type="sphere" size="0.007" pos="-0.009 -0.007 0.045"
                            rgba="0.1 0.1 0.1 1" contype="2" conaffinity="1"
                            friction="1.5 0.01 0.001"/>
                      <geom name="right_pad2" type="sphere" size="0.007" pos="0.009 -0.007 0.045"
                            rgba="0.1 0.1 0.1 1" contype="2" conaffinity="1"
                            friction="1.5 0.01 0.001"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>"""


def _slot_xml(k: int) -> str:
    """One free object body with a box and a capsule; sizes are overwritten per episode."""
    x, y = PARK_X - 0.25 * k, PARK_Y
    # Off-identity local poses keep geom_sameframe = 0 (per-env geom_pos/quat then apply).
    return f"""
    <body name="obj{k}" pos="{x} {y} 0.05">
      <freejoint name="obj{k}_free"/>
      <inertial pos="0 0 0" mass="0.15" diaginertia="2e-4 2e-4 2e-4"/>
      <geom name="obj{k}_box" type="box" size="0.03 0.03 0.03" pos="0 0 0.001"
            quat="0.9999 0 0 0.01414" rgba="0.8 0.3 0.3 1" contype="1" conaffinity="0"
            friction="1.0 0.02 0.001"/>
      <geom name="obj{k}_cap" type="capsule" size="0.01 0.01" pos="0 0 0.002"
            quat="0.9999 0 0 0.01414" rgba="0.8 0.3 0.3 1" contype="1" conaffinity="0"
            friction="1.0 0.02 0.001"/>
    </body>"""


def build_mjcf(num_slots: int = DEFAULT_NUM_SLOTS, box_pairs: tuple = ()) -> str:
    """The world's MJCF as a string, with `num_slots` free object bodies (1 target + rest).

    box_pairs: ((slot a, slot b), ...) explicit box-box contacts between object slots (e.g. a
    lid resting on its box, ``tasks.py``); default none, as in the grasp world.
    """
    if not 1 <= int(num_slots) <= 12:
        raise ValueError(f"num_slots must be in [1, 12], got {num_slots}")
    for a, b in box_pairs:
        if not (0 <= a < num_slots and 0 <= b < num_slots and a != b):
            raise ValueError(f"box_pairs entry {(a, b)} must name two slots in [0, {num_slots})")
    pairs = "".join(f'<pair geom1="obj{a}_box" geom2="obj{b}_box" friction="0.8 0.8 0.02 0.001 '
                    f'0.001"/>' for a, b in box_pairs)
    pairs = f"<contact>{pairs}</contact>" if pairs else ""
    slots = "".join(_slot_xml(k) for k in range(int(num_slots)))
    arm_ctrl = "".join(
        f'<position name="a{i + 1}" joint="j{i + 1}" kp="{ARM_KP[i]}" '
        f'ctrlrange="{ARM_RANGE[i][0]} {ARM_RANGE[i][1]}"/>' for i in range(7))
    home = " ".join(str(v) for v in HOME_QPOS)
    key_q = home + f" {FINGER_MAX} {FINGER_MAX}" + "".join(
        f" {PARK_X - 0.25 * k} {PARK_Y} 0.05 1 0 0 0" for k in range(int(num_slots)))
    key_ctrl = home + f" {FINGER_MAX} {FINGER_MAX}"
    return f"""<mujoco model="posa_grasp_world">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="pyramidal" solver="Newton"
          iterations="6" ls_iterations="8" impratio="10"/>
  <visual><global offwidth="640" offheight="480"/></visual>
  <default><geom contype="0" conaffinity="0"/></default>
  <custom>
    <!-- MJX only: per collision-function group, test just the nearest pairs (by rbound). -->
    <numeric name="max_geom_pairs" data="{MAX_GEOM_PAIRS}"/>
  </custom>
  <asset>
    <material name="default" rgba="1 1 1 1"/>
    <material name="table_mat" rgba="0.62 0.5 0.38 1"/>
  </asset>
  <worldbody>
    <light name="sun" directional="true" pos="0 0 2" dir="-0.3 0.2 -1" diffuse="0.8 0.8 0.8"/>
    <camera name="head" pos="{' '.join(str(v) for v in HEAD_CAM_POS)}"
            xyaxes="{_look_xyaxes(HEAD_CAM_POS, HEAD_CAM_TARGET)}" fovy="52"/>
    <geom name="floor" type="plane" size="3 3 0.1" pos="0 0 -0.75" rgba="0.45 0.45 0.42 1"
          contype="0" conaffinity="0"/>
    <geom name="table" type="plane" size="0.55 0.75 0.1" pos="0.35 0 0"
          rgba="0.62 0.5 0.38 1" contype="0" conaffinity="3" friction="0.8 0.02 0.001"/>
    {_arm_xml()}
    {slots}
  </worldbody>
  <actuator>
    {arm_ctrl}
    <position name="left_grip" joint="left_slide" kp="{GRIP_KP}" ctrlrange="0 {FINGER_MAX}"
              forcerange="-25 25"/>
    <position name="right_grip" joint="right_slide" kp="{GRIP_KP}" ctrlrange="0 {FINGER_MAX}"
              forcerange="-25 25"/>
  </actuator>
  {pairs}
  <keyframe>
    <key name="home" qpos="{key_q}" ctrl="{key_ctrl}"/>
  </keyframe>
</mujoco>
"""


class Ids(NamedTuple):
    """Static indices into the compiled model (numpy ints, safe to close over in jit)."""
    arm_qpos: np.ndarray      # [7] qpos addresses of j1..j7
    arm_dof: np.ndarray       # [7] dof addresses of j1..j7
    finger_qpos: np.ndarray   # [2] qpos addresses of the finger slides
    obj_body: np.ndarray      # [S] body ids of the slots
    obj_qpos: np.ndarray      # [S] qpos address of each slot's free joint (7 values each)
    obj_dof: np.ndarray       # [S] dof address of each slot's free joint (6 values each)
    obj_box_geom: np.ndarray  # [S]
    obj_cap_geom: np.ndarray  # [S]
    tcp_site: int
    hand_body: int
    cam: np.ndarray           # [2] camera ids of ("head", "wrist")
    table_geom: int
    floor_geom: int


def model_ids(model: mujoco.MjModel) -> Ids:
    """Look up the public names of a model built by `build_mjcf`."""
    def nid(kind, name):
        i = mujoco.mj_name2id(model, kind, name)
        if i < 0:
            raise KeyError(f"no {kind} named {name!r}")
        return i
    J, B, G = mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_GEOM
    nslot = sum(1 for b in range(model.nbody) if model.body(b).name.startswith("obj"))
    arm_j = [nid(J, n) for n in ARM_JOINTS]
    fin_j = [nid(J, n) for n in FINGER_JOINTS]
    obj_j = [nid(J, f"obj{k}_free") for k in range(nslot)]
    i32 = lambda v: np.asarray(v, np.int32)  # noqa: E731
    return Ids(
        arm_qpos=i32(model.jnt_qposadr[arm_j]), arm_dof=i32(model.jnt_dofadr[arm_j]),
        finger_qpos=i32(model.jnt_qposadr[fin_j]),
        obj_body=i32([nid(B, f"obj{k}") for k in range(nslot)]),
        obj_qpos=i32(model.jnt_qposadr[obj_j]), obj_dof=i32(model.jnt_dofadr[obj_j]),
        obj_box_geom=i32([nid(G, f"obj{k}_box") for k in range(nslot)]),
        obj_cap_geom=i32([nid(G, f"obj{k}_cap") for k in range(nslot)]),
        tcp_site=nid(mujoco.mjtObj.mjOBJ_SITE, "tcp"), hand_body=nid(B, "hand"),
        cam=i32([nid(mujoco.mjtObj.mjOBJ_CAMERA, n) for n in CAMERA_NAMES]),
        table_geom=nid(G, "table"), floor_geom=nid(G, "floor"))


@functools.lru_cache(maxsize=8)
def load_model(num_slots: int = DEFAULT_NUM_SLOTS, box_pairs: tuple = ()) -> mujoco.MjModel:
    """Compiled MuJoCo model (cached per slot count and pairs). Treat as read-only."""
    return mujoco.MjModel.from_xml_string(build_mjcf(num_slots, tuple(box_pairs)))
