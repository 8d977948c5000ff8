"""Seeded, vmap-able scene sampling: the paper's 5x5 grid, distractors, evaluation conditions.

Protocol (paper supplementary, "Training Data Setup"): 25 grid centres on the table; the target
is placed uniformly in a disk of radius r around a chosen centre with a uniform yaw; distractors
go to other centres with the same disk perturbation; 8 demos per centre = 200 per object.
Placements never overlap: each distractor tries ``_TRIES`` (cell, offset, yaw) candidates and
takes the first whose footprint rectangle (plus 1 cm) clears every placed one, the target's
widened by the open fingers' reach along its closing axis; if none clears, that slot is parked
off the table (``Scene.active`` says; rare with 4 distractors, more common with 6).

Slot 0 is always the target. ``ScenePrior`` is the static, validated description of what to
sample (a condition and its object pools); ``sample(rng, prior, ...)`` is pure JAX.

Seeds: generation and evaluation use disjoint integer ranges (TRAIN_SEEDS, EVAL_SEEDS);
``check_seeds`` enforces it; ``seed_key(seed)`` turns a seed into a PRNG key.

Appearance (consumed by ``posa_jax.sim.render``): table and floor colour + pattern (ids are the
renderer's: 0 plain, 1 checker, 2 stripes), light direction / colour / intensity, ambient.
Training ranges and the held-out ranges of the "unseen" conditions are disjoint (see
_APPEARANCE).
"""

from __future__ import annotations

import dataclasses

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from posa_jax.sim import assets, objects

CONDITIONS = ("basic", "unseen_background", "unseen_lighting", "distractors", "unseen_objects")
GRID_X = np.linspace(0.30, 0.62, 5).astype(np.float32)   # m, rows (away from the robot)
GRID_Y = np.linspace(-0.20, 0.20, 5).astype(np.float32)  # m, columns
NUM_CELLS = 25
GRID_CENTERS = np.stack(np.meshgrid(GRID_X, GRID_Y, indexing="ij"), -1).reshape(-1, 2)
MAX_DISK_RADIUS = 0.04
TRAIN_SEEDS = (0, 10**6)              # [lo, hi) seeds for demo generation
EVAL_SEEDS = (10**9, 10**9 + 10**6)  # [lo, hi) seeds for evaluation; disjoint from TRAIN_SEEDS
DEMOS_PER_CELL = 8
_TRIES = 16
_GAP = 0.01            # m, clearance between footprints
_FINGER_REACH = 0.062  # m, open pads' reach from the grasp centre along the closing axis
# Number of distractors a condition uses by default (the model needs 1 + this many slots).
CONDITION_DISTRACTORS = {"basic": 4, "unseen_background": 4, "unseen_lighting": 4,
                         "distractors": 6, "unseen_objects": 4}


@flax.struct.dataclass
class Scene:
    """One sampled scene (add a leading [B] axis for batches). S = number of slots."""
    obj_id: jax.Array       # [S] int32 catalog ids (slot 0 = target)
    active: jax.Array       # [S] bool, False = parked off the table
    pos: jax.Array          # [S,3] float32 initial positions (world)
    quat: jax.Array         # [S,4] float32 initial orientations (w, x, y, z)
    yaw: jax.Array          # [S] float32
    cell: jax.Array         # [] int32 target grid cell (0..24)
    condition: jax.Array    # [] int32 index into CONDITIONS
    obj_rgb_jitter: jax.Array  # [S,3] float32 added to catalog colours
    table_rgb: jax.Array    # [2,3] float32 pattern colours a, b
    table_pattern: jax.Array  # [] int32
    floor_rgb: jax.Array    # [2,3] float32
    floor_pattern: jax.Array  # [] int32
    light_dir: jax.Array    # [3] float32 unit, direction the light travels
    light_rgb: jax.Array    # [3] float32
    light_intensity: jax.Array  # [] float32
    ambient: jax.Array      # [] float32


@dataclasses.dataclass(frozen=True)
class ScenePrior:
    """Static description of what to sample; build with ``make_prior`` (it validates)."""
    condition: str
    num_slots: int
    num_distractors: int
    disk_radius: float
    targets: tuple          # catalog ids
    distractors: tuple      # catalog ids


def make_prior(condition: str = "basic", num_slots: int = assets.DEFAULT_NUM_SLOTS,
               num_distractors: int | None = None, disk_radius: float = 0.02,
               targets=None, distractors=None) -> ScenePrior:
    """Validated ScenePrior. Raises ValueError naming the valid range or names.

    Defaults per condition: targets are the training objects (unseen_objects: the held-out
    ones); distractors are training objects (distractors condition: training + held-out, 6 of
    them when the model has num_slots >= 7, else num_slots - 1). An explicit num_distractors
    above num_slots - 1 is an error.
    """
    if condition not in CONDITIONS:
        raise ValueError(f"unknown condition {condition!r}; valid: {', '.join(CONDITIONS)}")
    if num_distractors is None:  # the condition's count, capped by the model's slots
        num_distractors = min(CONDITION_DISTRACTORS[condition], int(num_slots) - 1)
    if not 0 <= num_distractors <= num_slots - 1:
        raise ValueError(f"num_distractors={num_distractors} must be in [0, num_slots - 1 = "
                         f"{num_slots - 1}] (the model has {num_slots} object slots)")
    if not 0.0 <= disk_radius <= MAX_DISK_RADIUS:
        raise ValueError(f"disk_radius={disk_radius} must be in [0, {MAX_DISK_RADIUS}] m")
    if targets is None:
        targets = objects.UNSEEN_NAMES if condition == "unseen_objects" else objects.TRAIN_NAMES
    if distractors is None:
        distractors = objects.TRAIN_NAMES + (
            objects.UNSEEN_NAMES if condition == "distractors" else ())
    t_ids = tuple(objects.index_of(n) for n in targets)
    d_ids = tuple(objects.index_of(n) for n in distractors)
    if not t_ids:
        raise ValueError("targets must name at least one object")
    if num_distractors and len(set(d_ids)) < 2:
        raise ValueError("distractors must name at least two objects (one may be the target)")
    return ScenePrior(condition, int(num_slots), int(num_distractors), float(disk_radius),
                      t_ids, d_ids)


def check_seeds(seeds, split: str) -> np.ndarray:
    """Seeds as int64 numpy; ValueError unless all lie in the split's range ('train'/'eval')."""
    ranges = {"train": TRAIN_SEEDS, "eval": EVAL_SEEDS}
    if split not in ranges:
        raise ValueError(f"split must be one of {tuple(ranges)}, got {split!r}")
    s = np.asarray(seeds, np.int64).reshape(-1)
    lo, hi = ranges[split]
    bad = s[(s < lo) | (s >= hi)]
    if bad.size:
        raise ValueError(f"{split} seeds must lie in [{lo}, {hi}); got e.g. {bad[:5].tolist()}")
    return s


def seed_key(seed) -> jax.Array:
    """PRNG key [2] uint32 for an integer seed (vmap-able over an int array)."""
    return jax.random.PRNGKey(jnp.asarray(seed, jnp.uint32))


def protocol(object_names, demos_per_cell: int = DEMOS_PER_CELL, first_seed: int = 0):
    """The generation protocol as lists: (object name, cell, seed) for 25 cells x demos."""
    tasks, seed = [], first_seed
    for name in object_names:
        objects.index_of(name)
        for cell in range(NUM_CELLS):
            for _ in range(demos_per_cell):
                tasks.append((name, cell, seed))
                seed += 1
    check_seeds([t[2] for t in tasks], "train" if first_seed < TRAIN_SEEDS[1] else "eval")
    return tasks


def _yaw_quat(yaw):
    return jnp.stack([jnp.cos(yaw / 2), jnp.zeros_like(yaw), jnp.zeros_like(yaw),
                      jnp.sin(yaw / 2)], -1)


def _disk(rng, radius, shape=()):
    k1, k2 = jax.random.split(rng)
    r = radius * jnp.sqrt(jax.random.uniform(k1, shape))
    a = jax.random.uniform(k2, shape, minval=-jnp.pi, maxval=jnp.pi)
    return jnp.stack([r * jnp.cos(a), r * jnp.sin(a)], -1)


def _u(rng, lo, hi, shape=()):
    return jax.random.uniform(rng, shape, jnp.float32, jnp.asarray(lo, jnp.float32),
                              jnp.asarray(hi, jnp.float32))


# Appearance ranges: (train, held-out). Colours per channel lo/hi.
_APPEARANCE = {
    "table_rgb": (((0.45, 0.34, 0.22), (0.72, 0.56, 0.40)),
                  ((0.05, 0.40, 0.50), (0.30, 0.80, 0.95))),
    "table_pattern": ((0, 2), (1,)),           # train: plain / stripes; held out: checker
    "floor_rgb": (((0.35, 0.35, 0.33), (0.55, 0.55, 0.52)),
                  ((0.60, 0.15, 0.10), (0.90, 0.35, 0.25))),
    "floor_pattern": ((0,), (1, 2)),
    "light_elev_deg": ((55.0, 80.0), (20.0, 40.0)),
    "light_azim_deg": ((150.0, 210.0), (-180.0, 180.0)),
    "light_intensity": ((0.8, 1.1), (0.35, 0.55)),   # held out: dim, or bright (1.4, 1.8)
    "ambient": ((0.25, 0.35), (0.08, 0.15)),
}


def _background(rng, unseen):
    """table_rgb [2,3], table_pattern [], floor_rgb [2,3], floor_pattern []."""
    ks = jax.random.split(rng, 4)
    out = []
    for i, name in enumerate(("table", "floor")):
        (tl, th), (ul, uh) = _APPEARANCE[f"{name}_rgb"]
        lo = jnp.where(unseen, jnp.asarray(ul), jnp.asarray(tl))
        hi = jnp.where(unseen, jnp.asarray(uh), jnp.asarray(th))
        rgb = _u(ks[2 * i], lo, hi, (3,))
        pats_t, pats_u = _APPEARANCE[f"{name}_pattern"]
        pick_t = jnp.asarray(pats_t, jnp.int32)[jax.random.randint(ks[2 * i + 1], (), 0,
                                                                    len(pats_t))]
        pick_u = jnp.asarray(pats_u, jnp.int32)[jax.random.randint(ks[2 * i + 1], (), 0,
                                                                    len(pats_u))]
        out += [jnp.stack([rgb, 0.7 * rgb]), jnp.where(unseen, pick_u, pick_t)]
    return out


def _lighting(rng, unseen):
    """light_dir [3], light_rgb [3], intensity [], ambient []."""
    ks = jax.random.split(rng, 7)
    sel = lambda key, name: jnp.where(  # noqa: E731
        unseen, _u(key, *_APPEARANCE[name][1]), _u(key, *_APPEARANCE[name][0]))
    elev = jnp.deg2rad(sel(ks[0], "light_elev_deg"))
    azim = jnp.deg2rad(sel(ks[1], "light_azim_deg"))
    direction = -jnp.stack([jnp.cos(elev) * jnp.cos(azim), jnp.cos(elev) * jnp.sin(azim),
                            jnp.sin(elev)])
    white = _u(ks[2], 0.92, 1.0, (3,))
    tint = jax.random.permutation(ks[3], jnp.stack(
        [1.0, _u(ks[4], 0.55, 0.7), _u(ks[5], 0.3, 0.5)]))
    intensity = sel(ks[6], "light_intensity")
    bright = _u(ks[6], 1.4, 1.8)
    intensity = jnp.where(unseen & jax.random.bernoulli(ks[4]), bright, intensity)
    ambient = sel(ks[5], "ambient")
    return direction, jnp.where(unseen, tint, white), intensity, ambient


def footprint(xy, yaw, center, half):
    """World footprint rectangle: (centre [...,2], axis u [...,2], axis v [...,2], half [...,2])."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    u = jnp.stack([c, s], -1)
    v = jnp.stack([-s, c], -1)
    ctr = xy + center[..., :1] * u + center[..., 1:] * v
    return ctr, u, v, half


def rects_overlap(a, b):
    """Separating-axis test of two footprint rectangles (broadcasting); True = overlap."""
    (c1, u1, v1, h1), (c2, u2, v2, h2) = a, b
    d = c2 - c1
    dot = lambda x, y: jnp.abs(jnp.sum(x * y, -1))  # noqa: E731
    sep = jnp.zeros(jnp.broadcast_shapes(d.shape[:-1]), bool)
    for ax in (u1, v1, u2, v2):
        r = (h1[..., 0] * dot(u1, ax) + h1[..., 1] * dot(v1, ax)
             + h2[..., 0] * dot(u2, ax) + h2[..., 1] * dot(v2, ax))
        sep = sep | (dot(d, ax) > r)
    return ~sep


def sample(rng: jax.Array, prior: ScenePrior, target: jax.Array | None = None,
           cell: jax.Array | None = None, distractor_rng: jax.Array | None = None) -> Scene:
    """Samples one scene. target: catalog id (None = uniform over prior.targets); cell: grid
    cell 0..24 (None = uniform); distractor_rng: draws the distractors (objects, cells,
    offsets, yaws) from this key instead of rng's, so the scene keeps rng's target pose,
    colours and appearance with other distractors around it (None: rng's own). Pure JAX; vmap
    over rng (and target / cell / distractor_rng)."""
    cat = objects.catalog_arrays()
    f_ctr, f_half = jnp.asarray(cat["foot_center"]), jnp.asarray(cat["foot_half"])
    rest_all = jnp.asarray(cat["rest_z"])
    S = prior.num_slots
    k_t, k_c, k_pose, k_d, k_bg, k_light, k_col = jax.random.split(rng, 7)
    if distractor_rng is not None:
        k_d = distractor_rng
    t_ids = jnp.asarray(prior.targets, jnp.int32)
    if target is None:
        target = t_ids[jax.random.randint(k_t, (), 0, t_ids.shape[0])]
    if cell is None:
        cell = jax.random.randint(k_c, (), 0, NUM_CELLS)
    target, cell = jnp.asarray(target, jnp.int32), jnp.asarray(cell, jnp.int32)
    centers = jnp.asarray(GRID_CENTERS)
    kp1, kp2 = jax.random.split(k_pose)
    xy = [centers[cell] + _disk(kp1, prior.disk_radius)]
    yaw = [_u(kp2, -jnp.pi, jnp.pi)]
    ids, active = [target], [jnp.array(True)]
    # the target's footprint grows by the open fingers' reach along its closing axis (local y)
    t_half = jnp.stack([f_half[target, 0], jnp.maximum(f_half[target, 1], _FINGER_REACH)])
    feet = [footprint(xy[0], yaw[0], f_ctr[target], t_half + _GAP / 2)]
    free = jnp.ones(NUM_CELLS, bool).at[cell].set(False)
    d_ids = jnp.asarray(prior.distractors, jnp.int32)
    for k in range(1, S):
        kk = jax.random.fold_in(k_d, k)
        ko, kc, kx, ky = jax.random.split(kk, 4)
        # distractor object: uniform over the pool minus the target
        logits = jnp.where(d_ids == target, -jnp.inf, 0.0)
        oid = d_ids[jax.random.categorical(ko, logits)]
        cand_cell = jax.random.categorical(kc, jnp.where(free, 0.0, -jnp.inf), shape=(_TRIES,))
        cand_xy = centers[cand_cell] + _disk(kx, prior.disk_radius, (_TRIES,))
        cand_yaw = _u(ky, -jnp.pi, jnp.pi, (_TRIES,))
        cand = footprint(cand_xy, cand_yaw, f_ctr[oid],
                         jnp.broadcast_to(f_half[oid] + _GAP / 2, (_TRIES, 2)))  # [T, ...]
        placed = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *feet)          # [k, ...]
        hit = rects_overlap(jax.tree_util.tree_map(lambda x: x[:, None], cand),
                            jax.tree_util.tree_map(lambda x: x[None], placed))    # [T, k]
        ok = jnp.all(~hit | ~jnp.stack(active)[None], axis=1)
        ok = ok & (k <= prior.num_distractors)
        first = jnp.argmax(ok)
        found = ok[first]
        park = jnp.array([assets.PARK_X - 0.25 * k, assets.PARK_Y], jnp.float32)
        xy.append(jnp.where(found, cand_xy[first], park))
        yaw.append(jnp.where(found, cand_yaw[first], 0.0))
        ids.append(oid)
        active.append(found)
        feet.append(jax.tree_util.tree_map(lambda x: x[first], cand))
        free = free.at[cand_cell[first]].set(free[cand_cell[first]] & ~found)
    obj_id = jnp.stack(ids)
    xy, yaw_a = jnp.stack(xy), jnp.stack(yaw)
    pos = jnp.concatenate([xy, rest_all[obj_id][:, None]], -1).astype(jnp.float32)
    cond = CONDITIONS.index(prior.condition)
    table_rgb, table_pat, floor_rgb, floor_pat = _background(
        k_bg, jnp.asarray(prior.condition == "unseen_background"))
    ldir, lrgb, lint, amb = _lighting(k_light, jnp.asarray(prior.condition == "unseen_lighting"))
    return Scene(
        obj_id=obj_id, active=jnp.stack(active), pos=pos, quat=_yaw_quat(yaw_a), yaw=yaw_a,
        cell=cell, condition=jnp.asarray(cond, jnp.int32),
        obj_rgb_jitter=_u(k_col, -0.04, 0.04, (S, 3)),
        table_rgb=table_rgb, table_pattern=table_pat, floor_rgb=floor_rgb,
        floor_pattern=floor_pat, light_dir=ldir, light_rgb=lrgb,
        light_intensity=jnp.asarray(lint, jnp.float32), ambient=jnp.asarray(amb, jnp.float32))
