"""Closed loop: the grasp head's prediction against the true grasp, episode by episode.

    python -m notes.grasp_head.trace CHECKPOINT TRIALS_PER_OBJECT > trace.txt

Basic held-out scenes of bread and carrot (the evaluation's seeds). For steps 0, 20, 40, and
20, 5 and 0 steps before the first close, one column each: the head's point error (cm), its
predicted turn against the true turn still to make (degrees, folded to [-90, 90)), and the
TCP's distance to the grasp point (cm). The head gives [point, cos 2y, sin 2y] in the world;
its turn is that yaw minus the hand's; with ``model.grasp_frame="hand"`` the head gives the turn
itself.
"""
import sys, numpy as np, jax, jax.numpy as jnp
from posa_jax import actions as actions_lib, evaluate as E, loading, policies
from posa_jax.data import stats as stats_lib
from posa_jax.models import policy as P
from posa_jax.sim.env import GraspEnv
from posa_jax.sim.expert import tcp_yaw
from posa_jax.sim import grasp_trials, objects
ck = sys.argv[1]; trials = int(sys.argv[2])
config, folder = loading.load_checkpoint(ck)
env = GraspEnv(loading.sim_of(config))
loaded = loading.resolve_policy(ck, env, 10)
pol, params, tok = loaded.parts()
base_act = pol.act
def act(params, pstate, st, t, rng):
    ps, a, info = base_act(params, pstate, st, t, rng)
    obs = policies.observe_batch(env, st)
    state = stats_lib.normalize(obs["state"], pol.stats, "state")
    hand_yaw = actions_lib.ee_reference(obs["state"])[1]
    _, enc = pol.model.apply({"params": params}, obs["images"], pstate["tokens"], state, None,
                             (obs["cam_K"], obs["cam_pose"]), True, hand_yaw,
                             method=P.PosAPolicy.observation_tokens)
    point, yaw = jax.vmap(pol.expert.grasp_pose)(st)
    hand = st.data.site_xmat[:, env.ids.tcp_site].reshape(-1, 3, 3)
    return ps, a, dict(gp_pred=enc["grasp_pred"], gp_true=point, yaw_true=yaw, yaw_hand=tcp_yaw(hand))
pol.act = act
ev = E.Evaluator(env, env.cfg.episode_length, 48)
scenes, keys, names, seeds = grasp_trials.make_trials(env, "basic", trials, ("bread", "carrot"))
tokens = jnp.asarray(tok([objects.instruction(n) for n in names]))
fn = jax.jit(E.make_rollout(env, pol, env.cfg.episode_length, True))
traj = jax.device_get(fn(params, keys, scenes, tokens, jax.random.PRNGKey(0)))
grip = np.asarray(traj["grip"]); succ = np.asarray(traj["success"]); ee = np.asarray(traj["ee"])
gpp = np.asarray(traj["gp_pred"]); gpt = np.asarray(traj["gp_true"])
yt, yh = np.asarray(traj["yaw_true"]), np.asarray(traj["yaw_hand"])
pt = gpp[..., :3] * np.array(P.ORACLE_SCALE) + np.array(P.ORACLE_CENTER)
def fold(a): return (a + np.pi / 2) % np.pi - np.pi / 2
hand_frame = config.model.get("grasp_frame", "world") == "hand"
for b in range(len(names)):
    closed = np.flatnonzero(grip[:, b] > 0.5); c = int(closed[0]) if closed.size else len(grip) - 1
    rows = []
    for t in (0, 20, 40, max(c - 20, 0), max(c - 5, 0), c):
        perr = 100 * np.linalg.norm(pt[t, b] - gpt[t, b])
        pred = 0.5 * np.arctan2(gpp[t, b, 4], gpp[t, b, 3])
        pred_turn = np.degrees(fold(pred if hand_frame else pred - yh[t, b]))
        true_turn = np.degrees(fold(yt[t, b] - yh[t, b]))
        tcp_err = 100 * np.linalg.norm(ee[t, b] - gpt[t, b])
        rows.append(f"t{t:3d}: head {perr:4.1f}cm turn {pred_turn:6.1f}/{true_turn:6.1f} tcp {tcp_err:4.1f}")
    print(f"{names[b]:6s} ok={int(succ[-1, b])} | " + " | ".join(rows))
