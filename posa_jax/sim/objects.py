"""Object catalog: sim analogues of the paper's props, each one box + one capsule (a slot's geoms).

Every object slot in the MJCF (``assets.py``) holds exactly one box geom and one capsule geom.
An object is a named composition of those two primitives (a part may be absent: it is then
shrunk to a 2 mm box/capsule hidden inside the other part). Per-episode shape is applied by
overwriting per-env ``mjx.Model`` fields (geom_size, geom_pos, geom_quat, geom_rgba,
geom_rbound, body_mass, body_inertia) inside the env's step; the field values come from
``catalog_arrays`` (numpy, indexed by catalog id inside jit). This keeps one compiled model for
the whole batch and exactly 2 geoms per slot (contact cost is per candidate pair).

Upright capsules stand on a box base (a capsule's round end balances on a point and falls).

Object frame: origin at the object's centre, local x the long axis; the gripper closes along
the object's local y (``grasp_yaw`` rotates that choice). ``rest_z`` is the origin's height
above the table when the object rests flat; ``grasp_z`` the TCP height above the table at grasp: the
centre height of the part the pads squeeze (pads above a capsule's equator slide off it).
"""

from __future__ import annotations

import dataclasses

import numpy as np

_Q_Z = (1.0, 0.0, 0.0, 0.0)                    # capsule axis along local z
_Q_X = (0.70710678, 0.0, 0.70710678, 0.0)      # capsule axis along local x
_Q_Y = (0.70710678, 0.70710678, 0.0, 0.0)      # capsule axis along local y
_AXIS_Q = {"x": _Q_X, "y": _Q_Y, "z": _Q_Z}
HIDDEN = 0.002  # m, size of an absent part


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    """One catalog entry. Sizes are MuJoCo half-sizes in metres; rgba in [0, 1]."""
    name: str
    phrase: str                      # used in the instruction: "pick up the {phrase}"
    box: tuple | None                # (hx, hy, hz) or None
    box_pos: tuple
    box_rgba: tuple
    cap: tuple | None                # (radius, half_length) or None
    cap_pos: tuple
    cap_axis: str                    # "x", "y" or "z"
    cap_rgba: tuple
    mass: float
    grasp_z: float
    grasp_yaw: float = 0.0


def _spec(name, phrase, box=None, box_pos=(0, 0, 0), box_rgba=(1, 1, 1, 1), cap=None,
          cap_pos=(0, 0, 0), cap_axis="z", cap_rgba=None, mass=0.1, grasp_z=0.03):
    return ObjectSpec(name, phrase, box, tuple(box_pos), tuple(box_rgba), cap, tuple(cap_pos),
                      cap_axis, tuple(cap_rgba if cap_rgba is not None else box_rgba),
                      float(mass), float(grasp_z))


# The paper's training props.
TRAIN_OBJECTS = (
    _spec("water_bottle", "water bottle", box=(0.022, 0.022, 0.012), box_pos=(0, 0, -0.066),
          box_rgba=(0.95, 0.95, 0.95, 1), cap=(0.027, 0.045), cap_axis="z",
          cap_rgba=(0.35, 0.65, 0.95, 1), mass=0.2, grasp_z=0.075),
    _spec("bread", "bread", box=(0.075, 0.034, 0.022), box_pos=(0, 0, -0.008),
          box_rgba=(0.80, 0.58, 0.32, 1), cap=(0.03, 0.045), cap_axis="x",
          cap_rgba=(0.66, 0.40, 0.18, 1), mass=0.1, grasp_z=0.03),
    _spec("carrot", "carrot", box=(0.018, 0.012, 0.01), box_pos=(0.072, 0, 0),
          box_rgba=(0.2, 0.6, 0.15, 1), cap=(0.018, 0.05), cap_axis="x",
          cap_rgba=(0.95, 0.45, 0.08, 1), mass=0.08, grasp_z=0.018),
    _spec("tissue_bag", "tissue bag", box=(0.06, 0.036, 0.04), box_rgba=(0.86, 0.9, 0.97, 1),
          cap=(0.008, 0.03), cap_pos=(0, 0, 0.042), cap_axis="x", cap_rgba=(0.3, 0.5, 0.85, 1),
          mass=0.08, grasp_z=0.04),
    _spec("chocolate_bag", "chocolate bag", box=(0.058, 0.034, 0.014),
          box_rgba=(0.45, 0.2, 0.5, 1), cap=(0.007, 0.03), cap_pos=(0.06, 0, 0), cap_axis="y",
          cap_rgba=(0.85, 0.7, 0.2, 1), mass=0.06, grasp_z=0.014),
    _spec("box", "box", box=(0.04, 0.034, 0.035), box_rgba=(0.72, 0.56, 0.36, 1),
          mass=0.12, grasp_z=0.035),
)

# Held out for the "unseen objects" condition (and as novel distractors).
UNSEEN_OBJECTS = (
    _spec("mug", "mug", box=(0.026, 0.026, 0.008), box_pos=(0, 0, -0.043),
          box_rgba=(0.85, 0.85, 0.85, 1), cap=(0.033, 0.012), cap_axis="z",
          cap_rgba=(0.8, 0.15, 0.15, 1), mass=0.15, grasp_z=0.045),
    _spec("banana", "banana", box=(0.012, 0.006, 0.006), box_pos=(0.085, 0, 0.004),
          box_rgba=(0.35, 0.25, 0.1, 1), cap=(0.02, 0.062), cap_axis="x",
          cap_rgba=(0.95, 0.85, 0.2, 1), mass=0.1, grasp_z=0.02),
    _spec("soap", "soap", box=(0.045, 0.03, 0.018), box_rgba=(0.95, 0.6, 0.7, 1),
          mass=0.09, grasp_z=0.018),
)

# Props of the long-horizon and spatial tasks (``tasks.py``); never grasp targets of the grasp
# task. The storage box is a solid block (objects do not collide with each other, so an object
# "in the box" rests on the table inside its footprint, hidden by it); its lid is a thin plate
# with a handle bar on top that rests on the box through one explicit contact pair.
PROP_OBJECTS = (
    _spec("storage_box", "box", box=(0.085, 0.055, 0.03), box_rgba=(0.55, 0.36, 0.2, 1),
          mass=0.6, grasp_z=0.03),
    _spec("lid", "lid", box=(0.088, 0.058, 0.005), box_rgba=(0.72, 0.5, 0.3, 1),
          cap=(0.009, 0.03), cap_pos=(0, 0, 0.018), cap_axis="x", cap_rgba=(0.2, 0.2, 0.25, 1),
          mass=0.05, grasp_z=0.023),
    _spec("plate", "plate", box=(0.07, 0.07, 0.004), box_rgba=(0.95, 0.95, 0.93, 1),
          mass=0.3, grasp_z=0.004),
)

CATALOG = TRAIN_OBJECTS + UNSEEN_OBJECTS + PROP_OBJECTS  # props last: grasp ids unchanged
NAMES = tuple(o.name for o in CATALOG)
PROP_NAMES = tuple(o.name for o in PROP_OBJECTS)
TRAIN_NAMES = tuple(o.name for o in TRAIN_OBJECTS)
UNSEEN_NAMES = tuple(o.name for o in UNSEEN_OBJECTS)


def index_of(name: str) -> int:
    """Catalog id of an object name; ValueError listing the valid names."""
    if name not in NAMES:
        raise ValueError(f"unknown object {name!r}; valid names: {', '.join(NAMES)}")
    return NAMES.index(name)


def instruction(name: str) -> str:
    """Language instruction for grasping `name`, e.g. 'pick up the bread'."""
    return f"pick up the {CATALOG[index_of(name)].phrase}"


def _part_extents(o: ObjectSpec) -> np.ndarray:
    """[2, 2, 3] (part, lo/hi, xyz) axis-aligned extents of the two parts, object frame."""
    out = np.zeros((2, 2, 3))
    bh = np.asarray(o.box if o.box else (HIDDEN,) * 3)
    bp = np.asarray(o.box_pos if o.box else (0, 0, 0), np.float64)
    out[0] = bp - bh, bp + bh
    r, h = o.cap if o.cap else (HIDDEN, HIDDEN)
    cp = np.asarray(o.cap_pos if o.cap else (0, 0, 0), np.float64)
    half = np.full(3, r)
    half["xyz".index(o.cap_axis)] += h
    out[1] = cp - half, cp + half
    return out


def catalog_arrays() -> dict[str, np.ndarray]:
    """Per-object model field values, stacked over the catalog (N = len(CATALOG)).

    Returns numpy arrays: box_size/box_pos/cap_size/cap_pos [N,3], box_quat/cap_quat [N,4],
    box_rgba/cap_rgba [N,4], box_rbound/cap_rbound [N], box_aabb/cap_aabb [N,6] (local
    centre, half sizes: MuJoCo C's broad phase uses it), mass [N], inertia [N,3], rest_z [N],
    grasp_z [N], grasp_yaw [N], radius [N] (bounding circle in the table plane), height [N],
    foot_center/foot_half [N,2] (footprint rectangle in the object frame, for overlap checks).
    All float32.
    """
    rows = []
    for o in CATALOG:
        ext = _part_extents(o)
        lo, hi = ext[:, 0].min(0), ext[:, 1].max(0)
        half = 0.5 * (hi - lo)
        r, h = o.cap if o.cap else (HIDDEN, HIDDEN)
        box = np.asarray(o.box if o.box else (HIDDEN,) * 3)
        inertia = o.mass / 3.0 * np.array([half[1] ** 2 + half[2] ** 2,
                                           half[0] ** 2 + half[2] ** 2,
                                           half[0] ** 2 + half[1] ** 2])
        corners = np.abs(ext).max(1)  # [2, 3]
        rows.append(dict(
            box_size=box, box_pos=o.box_pos if o.box else (0, 0, 0), box_quat=_Q_Z,
            cap_size=(r, h, 0.0), cap_pos=o.cap_pos if o.cap else (0, 0, 0),
            cap_quat=_AXIS_Q[o.cap_axis], box_rgba=o.box_rgba, cap_rgba=o.cap_rgba,
            box_rbound=np.linalg.norm(box), cap_rbound=r + h,
            box_aabb=np.r_[0.0, 0.0, 0.0, box], cap_aabb=(0.0, 0.0, 0.0, r, r, h + r),
            mass=o.mass, inertia=inertia,
            rest_z=-lo[2], grasp_z=o.grasp_z, grasp_yaw=o.grasp_yaw,
            radius=float(np.linalg.norm(corners[:, :2], axis=1).max()), height=hi[2] - lo[2],
            foot_center=0.5 * (lo[:2] + hi[:2]), foot_half=half[:2]))
    return {k: np.asarray([row[k] for row in rows], np.float32) for k in rows[0]}
