"""Long-horizon and spatial tasks as data: task specs, instructions, priors and scene sampling.

A ``TaskSpec`` names an instruction template, the objects that may fill it, the fixed props the
scene holds, the plan the expert follows (pick/place segments) and the stages the env detects:

    box_long       "open the box and put the {object} in it"
                   stages: open_put_down (lid lifted off the box and set down on the table),
                   pick_up (object lifted), put_in (object released inside the box footprint)
    place_side     "put the {object} on the {side}"   side in left / right / top
                   stages: pick_up, at_side
    carrot_plate   "grasp the {end} end of the {object} and place it {side} of the plate"
                   end in lower / upper, side in left / right; stages: pick_end, place_side

Sides and ends are as seen from the head camera: image right is world +y, image up is world -x
(away from the camera, which looks from +x); ``head_directions`` derives them from the camera.
A combination (object, side, end) fills the template; ``held_out`` combinations never appear in
training (``combos(spec, "train")``) and are the evaluation's unseen instructions.

Slots: 0 is the manipulated object, 1.. the spec's props in order (box_long: storage_box, lid;
carrot_plate: plate); the rest are parked off the table. ``sample(rng, prior, combo)`` is pure
JAX (vmap over rng and combo index) and returns (scene.Scene, Goal).
"""

from __future__ import annotations

import dataclasses
import string

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from posa_jax.sim import assets, objects, scene as scene_lib

SIDES = ("left", "right", "top")
ENDS = ("lower", "upper")


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """A task as data. Plan segments: (slot to pick, place kind) in order; place kinds:
    'aside' (the lid's put-aside spot), 'in_box', 'side' (named scene side), 'plate_side'."""
    name: str
    template: str
    targets: tuple              # object names allowed in {object}
    props: tuple                # catalog names in slots 1..
    sides: tuple = ("",)
    ends: tuple = ("",)
    plan: tuple = ()
    stages: tuple = ()
    held_out: tuple = ()        # (object, side, end) combos kept for evaluation
    episode_length: int = 200

    def fields(self) -> tuple:
        return tuple(f for _, f, _, _ in string.Formatter().parse(self.template) if f)


TASKS = {
    "box_long": TaskSpec(
        "box_long", "open the box and put the {object} in it",
        targets=("bread", "chocolate_bag", "carrot"), props=("storage_box", "lid"),
        plan=((2, "aside"), (0, "in_box")), stages=("open_put_down", "pick_up", "put_in"),
        held_out=(("carrot", "", ""),), episode_length=480),
    "place_side": TaskSpec(
        "place_side", "put the {object} on the {side}",
        targets=("bread", "chocolate_bag"), props=(), sides=SIDES,
        plan=((0, "side"),), stages=("pick_up", "at_side"),
        held_out=(("chocolate_bag", "top", ""),), episode_length=260),
    "carrot_plate": TaskSpec(
        "carrot_plate", "grasp the {end} end of the {object} and place it {side} of the plate",
        targets=("carrot",), props=("plate",), sides=("left", "right"), ends=ENDS,
        plan=((0, "plate_side"),), stages=("pick_end", "place_side"),
        held_out=(("carrot", "left", "upper"),), episode_length=280),
}

# Geometry of the layouts and stage tests (metres, world frame).
SIDE_POINTS = {"left": (0.45, -0.21), "right": (0.45, 0.21), "top": (0.30, 0.0)}
SIDE_MARGIN = {"left": 0.15, "right": 0.15, "top": 0.11}  # distance past the centre, along dir
SCENE_CENTER = (0.45, 0.0)
PLATE_GAP = 0.16            # place point offset from the plate centre
END_OFFSET = 0.022          # grasp point offset from the carrot centre along its axis
LID_ASIDE_DX = 0.2          # lid put-aside spot: this far from the box toward the camera


def get_task(name: str) -> TaskSpec:
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; valid: {', '.join(TASKS)}")
    return TASKS[name]


def head_directions() -> dict[str, np.ndarray]:
    """Unit table-plane directions [2] of 'right', 'left', 'top' in the head camera's view."""
    pos, tgt = np.asarray(assets.HEAD_CAM_POS), np.asarray(assets.HEAD_CAM_TARGET)
    fwd = (tgt - pos) / np.linalg.norm(tgt - pos)
    x = np.cross(fwd, [0.0, 0.0, 1.0])
    up = np.cross(x, fwd)
    right = x[:2] / np.linalg.norm(x[:2])
    top = up[:2] / np.linalg.norm(up[:2])
    return dict(right=right, left=-right, top=top)


def combos(spec: TaskSpec, split: str = "all") -> list[tuple[str, str, str]]:
    """(object, side, end) fillings of the template: 'all', 'train' (minus held-out), 'eval'
    (the held-out ones)."""
    every = [(o, s, e) for o in spec.targets for s in spec.sides for e in spec.ends]
    held = set(spec.held_out)
    if split == "all":
        return every
    if split == "train":
        return [c for c in every if c not in held]
    if split == "eval":
        return [c for c in every if c in held]
    raise ValueError(f"split must be 'all', 'train' or 'eval', got {split!r}")


def instruction(spec: TaskSpec, combo) -> str:
    obj, side, end = combo
    phrase = objects.CATALOG[objects.index_of(obj)].phrase
    return spec.template.format(object=phrase, side=side, end=end)


@flax.struct.dataclass
class Goal:
    """What the instruction asks for, per episode (leading [B] for batches)."""
    combo: jax.Array     # [] int32 index into ``prior.combos``
    side: jax.Array      # [] int32 index into SIDES (-1: none)
    end: jax.Array       # [] int32 index into ENDS (-1: none)
    place_xy: jax.Array  # [2] float32 world point of a scene-side placement / lid put-aside
    end_sign: jax.Array  # [] float32 grasp offset sign along the object's local x (0: centre)


@dataclasses.dataclass(frozen=True)
class TaskPrior:
    """Static, validated description of one task's scenes (build with ``make_prior``)."""
    task: str
    num_slots: int
    combos: tuple            # ((object, side, end), ...)
    disk_radius: float = 0.02


def make_prior(task: str, combos_=None, split: str = "train",
               num_slots: int = assets.DEFAULT_NUM_SLOTS) -> TaskPrior:
    """Validated TaskPrior. combos_: explicit (object, side, end) tuples (default: the split's).

    ValueError when the task is unknown, the slots cannot hold the object and props, a combo
    names an object or side/end absent from the scene or the template, or the template names
    a field the task cannot fill.
    """
    spec = get_task(task)
    if num_slots < 1 + len(spec.props):
        raise ValueError(f"task {task!r} needs {1 + len(spec.props)} object slots, model has "
                         f"{num_slots}")
    for p in spec.props:
        objects.index_of(p)
    fields = set(spec.fields())
    if not fields <= {"object", "side", "end"}:
        raise ValueError(f"template {spec.template!r} has unknown fields {fields}")
    chosen = tuple(tuple(c) for c in (combos(spec, split) if combos_ is None else combos_))
    if not chosen:
        raise ValueError(f"task {task!r} has no {split!r} combinations")
    present = set(spec.targets)
    for obj, side, end in chosen:
        text = spec.template.format(object=obj, side=side, end=end)
        if obj not in present:
            raise ValueError(f"instruction {text!r} names {obj!r}, which is not in the "
                             f"{task!r} scene (objects there: {', '.join(spec.targets)}; "
                             f"props: {', '.join(spec.props) or 'none'})")
        if side not in spec.sides or end not in spec.ends:
            raise ValueError(f"instruction {text!r}: side {side!r} / end {end!r} not among "
                             f"{spec.sides} / {spec.ends}")
    return TaskPrior(task, int(num_slots), chosen)


def _yaw_quat(yaw):
    return jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)], -1)


def _u(k, lo, hi, shape=()):
    return jax.random.uniform(k, shape, jnp.float32, lo, hi)


def _layout(spec: TaskSpec, k, side):
    """xy [P+1, 2], yaw [P+1], place_xy [2] for slot 0 and the props."""
    ks = jax.random.split(k, 8)
    if spec.name == "box_long":
        m = jnp.where(jax.random.bernoulli(ks[0]), 1.0, -1.0)   # which half holds the box
        box = jnp.stack([_u(ks[1], 0.38, 0.44), m * _u(ks[2], 0.09, 0.13)])
        obj = jnp.stack([_u(ks[3], 0.36, 0.56), -m * _u(ks[4], 0.09, 0.15)])
        yaw_box = _u(ks[5], -0.25, 0.25)
        xy = jnp.stack([obj, box, box])
        yaw = jnp.stack([_u(ks[6], -jnp.pi, jnp.pi), yaw_box, yaw_box])
        aside = box + jnp.stack([LID_ASIDE_DX + _u(ks[7], -0.01, 0.02), -m * 0.02])
        return xy, yaw, aside
    if spec.name == "place_side":
        obj = jnp.stack([_u(ks[0], 0.40, 0.50), _u(ks[1], -0.05, 0.05)])
        pts = jnp.asarray([SIDE_POINTS[s] for s in SIDES], jnp.float32)
        place = pts[side] + jnp.stack([_u(ks[2], -0.015, 0.015), _u(ks[3], -0.015, 0.015)])
        return obj[None], _u(ks[4], -jnp.pi, jnp.pi)[None], place
    if spec.name == "carrot_plate":
        plate = jnp.stack([_u(ks[0], 0.57, 0.60), _u(ks[1], -0.03, 0.03)])
        obj = jnp.stack([_u(ks[2], 0.37, 0.41), _u(ks[3], -0.05, 0.05)])
        flip = jnp.where(jax.random.bernoulli(ks[4]), jnp.pi, 0.0)
        yaw = jnp.stack([_u(ks[5], -0.9, 0.9) + flip, _u(ks[6], -0.3, 0.3)])
        return jnp.stack([obj, plate]), yaw, plate
    raise ValueError(f"no layout for task {spec.name!r}")


def sample(rng: jax.Array, prior: TaskPrior, combo: jax.Array | None = None):
    """(scene.Scene, Goal) of one episode; combo: index into prior.combos (None = uniform).
    Appearance follows the grasp world's training ranges (condition 'basic')."""
    spec = get_task(prior.task)
    k_base, k_c, k_lay = jax.random.split(rng, 3)
    base = scene_lib.sample(k_base, scene_lib.make_prior(
        "basic", num_slots=prior.num_slots, num_distractors=0))
    table = np.asarray([[objects.index_of(o), SIDES.index(s) if s else -1,
                         ENDS.index(e) if e else -1] for o, s, e in prior.combos], np.int32)
    if combo is None:
        combo = jax.random.randint(k_c, (), 0, len(prior.combos))
    combo = jnp.asarray(combo, jnp.int32)
    oid, side, end = (jnp.asarray(table)[combo, j] for j in range(3))
    xy, yaw, place = _layout(spec, k_lay, jnp.maximum(side, 0))
    n = xy.shape[0]
    cat = objects.catalog_arrays()
    prop_ids = [objects.index_of(p) for p in spec.props]
    ids = jnp.concatenate([oid[None], jnp.asarray(prop_ids, jnp.int32)]).astype(jnp.int32)
    z = jnp.asarray(cat["rest_z"])[ids]
    if spec.name == "box_long":  # the lid rests on top of the box
        box_h = float(cat["height"][objects.index_of("storage_box")])
        z = z.at[2].add(box_h)
    pos = base.pos.at[:n].set(jnp.concatenate([xy, z[:, None]], -1))
    yaw_all = base.yaw.at[:n].set(yaw)
    # end_sign: grasp at local x = sign * END_OFFSET so the point is the named end (upper =
    # farther from the head camera = larger along 'top')
    top = jnp.asarray(head_directions()["top"], jnp.float32)
    axis_top = jnp.cos(yaw[0]) * top[0] + jnp.sin(yaw[0]) * top[1]
    want = jnp.where(end == ENDS.index("upper"), 1.0, -1.0)
    end_sign = jnp.where(end >= 0, want * jnp.sign(axis_top), 0.0)
    sc = base.replace(obj_id=base.obj_id.at[:n].set(ids),
                      active=jnp.arange(prior.num_slots) < n, pos=pos.astype(jnp.float32),
                      quat=_yaw_quat(yaw_all), yaw=yaw_all)
    return sc, Goal(combo=combo, side=side, end=end, place_xy=place.astype(jnp.float32),
                    end_sign=end_sign.astype(jnp.float32))


def sim_overrides(task: str) -> dict:
    """Sim config values a task env needs (contact pairs, episode length)."""
    spec = get_task(task)
    pairs = ((2, 1),) if spec.name == "box_long" else ()
    return dict(box_pairs=pairs, episode_length=spec.episode_length)
