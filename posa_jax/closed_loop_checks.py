"""The closed-loop half of ``posa_jax.diagnose``: rollouts of a policy in evaluation scenes or
in the demos' own (rebuilt from their metadata), with motion, grasp-point and gripper numbers.

    from posa_jax.closed_loop_checks import closed_loop, demo_trials
    closed_loop(env, policy, params, tokenizer, demo_trials(env, episodes), episodes)
"""

from __future__ import annotations

import posa_jax  # noqa: F401  (XLA CPU flag before jax)

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from posa_jax import evaluate as E
from posa_jax.data import generate
from posa_jax.sim import assets, objects, scene as scene_lib

# compiled, as the generator runs it
_demo_scenes = jax.jit(generate.demo_scenes, static_argnums=0)


def demo_trials(env, episodes, condition: str | None = None,
                new_distractors: int | None = None):
    """The scenes the demos ``episodes`` were recorded in, rebuilt from their metadata (object,
    seed, grid cell, condition) by the generator's own ``demo_scenes``: (scenes, env keys,
    object names). The first observation of a rollout from them is the demo's first frame.

    A changed demo scene, for robustness in scenes a small policy can solve: ``condition``
    samples every scene under that condition instead of the demo's (same seed, so the target's
    pose, colour jitter and env key stay the demo's; the condition's appearance ranges and
    distractor pool apply), and ``new_distractors`` = k >= 1 redraws the distractors (objects
    and places; ``generate.demo_scenes``)."""
    if new_distractors is not None and new_distractors < 1:
        raise ValueError(f"new_distractors={new_distractors}: give k >= 1 (one redraw per k), "
                         f"or None for the demos' own distractors")
    metas = [ep["episode_metadata"] for ep in episodes]
    parts = [_demo_scenes(  # one demo at a time: one compile per condition
        scene_lib.make_prior(condition or m["condition"], num_slots=int(env.cfg.num_slots),
                             disk_radius=float(env.cfg.disk_radius)),
        jnp.asarray([m["seed"]], jnp.int32),
        jnp.asarray([objects.index_of(m["object"])], jnp.int32),
        jnp.asarray([m["grid_cell"]], jnp.int32), new_distractors) for m in metas]
    scenes, keys = (jax.tree.map(lambda *xs: jnp.concatenate(xs), *[p[k] for p in parts])
                    for k in (0, 1))
    return scenes, keys, [m["object"] for m in metas]


def first_grasp(grip: np.ndarray, opening: np.ndarray, hold: float = 0.01) -> int | None:
    """The first step t at which one episode's gripper command (bool [T]) was closed for the 5
    steps up to t while the fingers (opening [T], m) stayed more than ``hold`` apart for the
    last 3 of them: stopped by an object. None if it never grasped."""
    for t in range(4, len(grip)):
        if grip[t - 4:t + 1].all() and (opening[t - 2:t + 1] > hold).all():
            return t
    return None


def gripper_events(grip: np.ndarray, opening: np.ndarray, ended: np.ndarray, replan: int,
                   hold: float = 0.01, ee_z: np.ndarray | None = None,
                   lift: float = 0.05) -> dict:
    """What the gripper did in closed loop: grip (command 0/1) and opening (m) [T, B] after
    each control step, ended int [B] (steps the episode ran). An episode *grasped* at step t
    when the command was closed for the 5 steps up to t and the fingers stayed more than
    ``hold`` apart for the last 3 of them (stopped by an object; an empty hand closes to
    about 1 mm). Returns the fractions of episodes that ever commanded a close, that grasped,
    and of the grasping ones that later commanded open again; how many of those reopenings
    came on a replan step (t % replan == 0, the first action of a new chunk); the mean first
    close step (of the episodes that closed). With ``ee_z`` [T, B] (end-effector height, m):
    the fraction of the grasping episodes that raised the end effector by ``lift`` above its
    height at the grasp while still closed (what success needs next), and the fraction that
    instead lowered it by as much."""
    grip, opening = np.asarray(grip) > 0.5, np.asarray(opening)
    ee_z = None if ee_z is None else np.asarray(ee_z)
    t_len, b = grip.shape
    live = np.arange(t_len)[:, None] < np.asarray(ended)[None]
    grip = grip & live
    closed_any = grip.any(0)
    grasped, reopened, at_replan, first = np.zeros(b, bool), np.zeros(b, bool), [], []
    lifted, lowered = np.zeros(b, bool), np.zeros(b, bool)
    for e in range(b):
        g, o = grip[:, e], opening[:, e]
        if closed_any[e]:
            first.append(int(np.argmax(g)))
        h = first_grasp(g, o, hold)
        if h is None:
            continue
        grasped[e] = True
        opens = np.flatnonzero(~g[h:] & live[h:, e]) + h
        if len(opens):
            reopened[e] = True
            at_replan.append(bool(opens[0] % replan == 0))
        if ee_z is not None:
            stop = int(opens[0]) if len(opens) else int(ended[e])
            dz = ee_z[h:max(stop, h + 1), e] - ee_z[h, e]
            lifted[e], lowered[e] = dz.max() >= lift, dz.min() <= -lift
    return dict(closed_episodes=float(closed_any.mean()), grasped_episodes=float(grasped.mean()),
                reopened_after_grasp=float(reopened[grasped].mean()) if grasped.any() else None,
                reopen_on_replan_step=float(np.mean(at_replan)) if at_replan else None,
                mean_first_close_step=float(np.mean(first)) if first else None,
                **({} if ee_z is None else dict(
                    lifted_after_grasp=float(lifted[grasped].mean()) if grasped.any() else None,
                    lowered_after_grasp=float(lowered[grasped].mean()) if grasped.any()
                    else None)))


def close_nearest(grip, ee, scenes, ended, reach: float = 0.02) -> dict:
    """Where each episode's first close command came (grip [T, B] 0/1 commands and ee [T, B, 3]
    after each step, ended [B] steps run): the object whose footprint rectangle
    (``scene.footprint`` of the catalog's, at the scene's initial poses; ``scenes`` [B]) lies
    nearest the TCP in xy, among the placed ones (slot 0 the target). Counts of first closes
    within ``reach`` of the target's footprint, within it of a distractor's (and not nearer the
    target's), and near neither: a policy drawn to a distractor closes on it, a lost one on
    nothing. Objects pushed before the close are judged where they started."""
    cat = objects.catalog_arrays()
    ids = np.asarray(scenes.obj_id)
    ctr, u, v, half = (np.asarray(x) for x in scene_lib.footprint(
        np.asarray(scenes.pos)[..., :2], np.asarray(scenes.yaw), cat["foot_center"][ids],
        cat["foot_half"][ids]))                                          # [B, S, 2] each
    grip = (np.asarray(grip) > 0.5) & (np.arange(len(grip))[:, None] < np.asarray(ended)[None])
    out = dict(closes=0, target=0, distractor=0, neither=0)
    for b in np.flatnonzero(grip.any(0)):
        rel = np.asarray(ee)[int(np.argmax(grip[:, b])), b, :2] - ctr[b]   # [S, 2]
        local = np.stack([(rel * u[b]).sum(-1), (rel * v[b]).sum(-1)], -1)
        d = np.linalg.norm(np.maximum(np.abs(local) - half[b], 0.0), axis=-1)
        d = np.where(np.asarray(scenes.active)[b], d, np.inf)
        j = int(np.argmin(d))
        out["closes"] += 1
        out["neither" if d[j] > reach else "target" if j == 0 else "distractor"] += 1
    return out


def tcp_position_fn(num_slots: int):
    """q [N, 7] arm joints -> TCP position [N, 3] (m), by MuJoCo C forward kinematics of the
    world's arm (the same for every scene)."""
    model = assets.load_model(int(num_slots))
    data, ids = mujoco.MjData(model), assets.model_ids(model)

    def tcp_position(q):
        out = []
        for row in np.asarray(q, np.float64):
            data.qpos[ids.arm_qpos] = row
            mujoco.mj_kinematics(model, data)
            out.append(data.site_xpos[ids.tcp_site].copy())
        return np.asarray(out).reshape(-1, 3)

    return tcp_position


def tcp_height_fn(num_slots: int):
    """q [N, 7] arm joints -> TCP height [N] (m): ``tcp_position_fn``'s third coordinate."""
    position = tcp_position_fn(num_slots)
    return lambda q: position(q)[:, 2]


def demo_hold_opening(ep, settle: int = 5) -> float | None:
    """A demo's finger opening (m) while it holds its object: the median over the steps from
    ``settle`` after its first close command to its end; None if it never closes."""
    g = np.asarray(ep["action"])[:, -1] > 0.5
    if not g.any():
        return None
    c = int(np.argmax(g))
    return float(np.median(np.asarray(ep["state"])[c + settle:, 7][g[c + settle:]]))


def post_grasp_plans(grip, opening, plan, ee_z, ended, replan: int, tcp_height,
                     lift: float = 0.05, hold_opening=None, tol: float = 0.002,
                     hold: float = 0.01, yaw_err=None) -> dict:
    """What the policy planned right after each grasp (``first_grasp``): at the first replan
    step r after it (r % replan == 0; episodes with r >= ended are skipped), the executed
    chunk ``plan`` [T, B, K, 17] planned at r: whether its TCP height at its last step (joint
    targets, ``tcp_height``) is at least ``lift`` above the TCP at r (``plans_lift``), whether
    it keeps the gripper closed for its first ``replan`` steps (``plans_closed``), and whether
    the TCP rose by ``lift`` within the next K steps (``lifted``). grip, opening, ee_z [T, B];
    ended int [B]. With ``hold_opening`` [B] (each episode's demo holding its object, m; None
    entries skipped), the same split into grasps whose opening at r is within ``tol`` of it
    (``as_demo``: the object held as the demo held it) and the others. With ``yaw_err`` [T, B]
    (rad, the rollout's): also each group's mean yaw error at the grasp step, in degrees."""
    grip, opening, ee_z = np.asarray(grip) > 0.5, np.asarray(opening), np.asarray(ee_z)
    plan, t_len = np.asarray(plan), grip.shape[0]
    rows = []
    for e in range(grip.shape[1]):
        h = first_grasp(grip[:, e], opening[:, e], hold)
        if h is None:
            continue
        r = (h // replan + 1) * replan
        if r >= min(t_len, int(ended[e])):
            continue
        chunk, z = plan[r, e], ee_z[r - 1, e]
        horizon = min(t_len - 1, r + chunk.shape[0] - 1)
        row = dict(plans_lift=bool(tcp_height(chunk[-1:, 9:16])[0] - z >= lift),
                   plans_closed=bool((chunk[:replan, -1] > 0.5).all()),
                   lifted=bool(ee_z[r:horizon + 1, e].max() - z >= lift))
        if yaw_err is not None:
            row["yaw_error_deg"] = float(np.degrees(np.asarray(yaw_err)[h, e]))
        if hold_opening is not None and hold_opening[e] is not None:
            row["as_demo"] = bool(abs(opening[r, e] - hold_opening[e]) <= tol)
        rows.append(row)

    keys = ("plans_lift", "plans_closed", "lifted") + (
        () if yaw_err is None else ("yaw_error_deg",))

    def share(sel):
        return dict(grasps=len(sel), **{k: float(np.mean([r[k] for r in sel])) if sel else None
                                        for k in keys})

    out = share(rows)
    if hold_opening is not None:
        out["held_as_demo"] = share([r for r in rows if r.get("as_demo") is True])
        out["held_otherwise"] = share([r for r in rows if r.get("as_demo") is False])
    return out


def close_heights(grip, ee_z, plan, replan: int, tcp_height, demos, success=None,
                  opening=None) -> dict:
    """Where each episode's first close command came, against its demo's close in the same
    scene: ``tcp_above_demo_mm``, the TCP height when the command came minus the demo's TCP
    height at its own close (both observed before that step); ``target_above_demo_mm``, the
    same for the TCP height of the joint targets that step executed (``tcp_height``); and
    ``descent_mm_per_step``, the TCP's fall over the 3 steps before the close. A close planned
    too high shows in both heights; an arm lagging behind its targets in the first alone.
    grip, ee_z [T, B] (ee_z after each step), plan [T, B, K, 17] (the executed chunk, the
    action of step t at t % replan), demos: the B demo episodes. Quartiles (25, 50, 75) over
    the episodes that closed, and with ``success`` [T, B] also over the successful and the
    failed ones; ``per_close_mm``: [TCP, target, descent] of every close, in episode order,
    with ``opening`` [T, B] (m) a fourth entry: 1 if the episode grasped (``first_grasp``)."""
    grip, ee_z, plan = np.asarray(grip) > 0.5, np.asarray(ee_z), np.asarray(plan)
    rows = []
    for e, ep in enumerate(demos):
        demo_grip = np.asarray(ep["action"])[:, -1] > 0.5
        if not grip[:, e].any() or not demo_grip.any():
            continue
        c, d = int(np.argmax(grip[:, e])), int(np.argmax(demo_grip))
        z_obs = ee_z[c - 1, e] if c else float(np.asarray(ep["ee_pos"])[0, 2])
        demo_z = float(np.asarray(ep["ee_pos"])[d, 2])
        target = tcp_height(plan[c, e, c % replan, 9:16][None])[0]
        demo_target = tcp_height(np.asarray(ep["action"])[d, 9:16][None])[0]
        fall = (ee_z[c - 4, e] - ee_z[c - 1, e]) / 3 if c >= 4 else float("nan")
        rows.append(dict(tcp_above_demo_mm=1e3 * (z_obs - demo_z),
                         target_above_demo_mm=1e3 * (target - demo_z),
                         demo_target_above_mm=1e3 * (demo_target - demo_z),
                         descent_mm_per_step=1e3 * fall,
                         success=None if success is None else bool(np.asarray(success)[-1, e]),
                         grasped=None if opening is None else
                         first_grasp(grip[:, e], np.asarray(opening)[:, e]) is not None))

    def quartiles(sel):
        out = dict(closes=len(sel))
        for k in keys + ("demo_target_above_mm",):
            v = np.asarray([r[k] for r in sel], float)
            v = v[np.isfinite(v)]
            out[k] = [float(x) for x in np.percentile(v, [25, 50, 75])] if len(v) else None
        return out

    keys = ("tcp_above_demo_mm", "target_above_demo_mm", "descent_mm_per_step")
    out = quartiles(rows)
    out["per_close_mm"] = [[round(float(r[k]), 1) for k in keys]
                           + ([] if r["grasped"] is None else [int(r["grasped"])]) for r in rows]
    if success is not None:
        out["successful"] = quartiles([r for r in rows if r["success"]])
        out["failed"] = quartiles([r for r in rows if not r["success"]])
    return out


def closed_loop(env, pol, params, tok, trials, demos=None, draws: int = 1) -> dict:
    """Rollouts from ``trials`` = (scenes, env keys, object names) of
    ``sim.grasp_trials.make_trials`` or ``demo_trials``, each scene ``draws`` times in one
    batch (another flow noise each). With ``demos`` (the episodes of ``demo_trials``) also how
    far the end effector is from the demo's at control steps 5, 10, 30 and 60 (m, mean), and
    ``first_frame_error``: the largest |pixel difference| (0-255) between the first head-camera
    image the policy saw and the demo's (0, or a level of float rounding at another batch size,
    when the scenes were rebuilt right; another seed: ~200), and ``post_grasp``
    (``post_grasp_plans``: did the chunk planned after each grasp lift, split by whether the
    object is held as the demo held it) and ``close_height`` (``close_heights``: how high the
    first close came, against the demo's). Always: ``close_nearest``, which object the first
    close came at (the target, a distractor or neither)."""
    sc, keys, names = trials[:3]
    if draws > 1:
        sc, keys = (jax.tree.map(lambda x: jnp.concatenate([x] * draws), v) for v in (sc, keys))
        names, demos = names * draws, None if demos is None else demos * draws
    tokens = jnp.asarray(tok([objects.instruction(n) for n in names]))
    rollout = E.make_rollout(env, pol, int(env.cfg.episode_length), record_obs=demos is not None)
    traj = jax.device_get(jax.jit(rollout)(params, keys, sc, tokens, jax.random.PRNGKey(0)))
    m = E.episode_metrics(traj)
    ee = np.asarray(traj["ee"])                      # [T, B, 3], after each step
    step = np.linalg.norm(np.diff(ee, axis=0), axis=-1)
    out = dict(episodes=len(names), success_rate=float(m["success"].mean()),
               median_ee_travel_per_step_m=float(np.median(step)),
               mean_path_length_m=float(np.mean(m["path_length"])),
               mean_reversals=float(np.mean(m["reversals"])),
               closest_to_grasp_point_m=float(np.mean(np.asarray(traj["dist"]).min(0))))
    out["gripper"] = gripper_events(traj["grip"], traj["opening"], m["steps_run"],
                                    int(getattr(pol, "k", 1)), ee_z=ee[..., 2],
                                    lift=float(env.cfg.lift_height))
    out["close_nearest"] = close_nearest(traj["grip"], ee, sc, m["steps_run"])
    if demos is not None:
        seen = np.asarray(traj["images"])[0, :, 0].astype(np.int32)     # [B, H, W, 3] at t = 0
        demo = np.stack([ep["head_image"][0] for ep in demos]).astype(np.int32)
        out["first_frame_error"] = float(np.abs(seen - demo).max())
        out["ee_from_demo_m"] = {str(t): float(np.mean([
            np.linalg.norm(ee[t - 1, b] - ep["ee_pos"][min(t, len(ep["ee_pos"]) - 1)])
            for b, ep in enumerate(demos)])) for t in (5, 10, 30, 60)}
        if "plan" in traj:
            out["post_grasp"] = post_grasp_plans(
                traj["grip"], traj["opening"], traj["plan"], ee[..., 2], m["steps_run"],
                int(pol.k), tcp_height_fn(env.cfg.num_slots), float(env.cfg.lift_height),
                [demo_hold_opening(ep) for ep in demos], yaw_err=traj.get("yaw_err"))
            out["close_height"] = close_heights(
                traj["grip"], ee[..., 2], traj["plan"], int(pol.k),
                tcp_height_fn(env.cfg.num_slots), demos, traj["success"], traj["opening"])
    return out
