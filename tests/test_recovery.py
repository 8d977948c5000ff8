"""posa_jax.data.recovery: the branch rule, the expert's takeover and the augmented dataset.

The "policy" is scripted so that each branch kind happens on purpose, in MJX (no rendering):
env 0 is the expert with its grasp yaw turned by 0.35 rad (it closes on the object off the
grasp yaw), env 1 the plain expert (it closes on the grasp point), env 2 holds the home pose
with the hand open (never grasps)."""

import posa_jax  # noqa: F401  (XLA CPU flag before jax)

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from posa_jax.data import recovery, rlds
from posa_jax.sim import assets, defaults, env as env_lib, expert as expert_lib

TURN = 0.35
TIMEOUT = 100


class _TurnedExpert(expert_lib.Expert):
    def __init__(self, env, turn):
        super().__init__(env)
        self.turn = turn

    def grasp_pose(self, state):
        point, yaw = super().grasp_pose(state)
        return point, yaw + self.turn


class _Scripted:
    """Per env b: the expert aiming ``turn[b]`` off the grasp yaw, or (``still[b]``) home."""

    def __init__(self, env, turn, still):
        self.env, self.turn, self.still = env, jnp.asarray(turn), jnp.asarray(still)
        self.home = jnp.concatenate([jnp.zeros(9), jnp.asarray(assets.HOME_QPOS, jnp.float32),
                                     jnp.zeros(1)]).astype(jnp.float32)

    def init(self, params, rng, states, tokens):
        keys = jax.random.split(rng, tokens.shape[0])
        return jax.vmap(expert_lib.Expert(self.env).init)(keys, states)

    def act(self, params, pstate, states, t, rng):
        acts, pstate = jax.vmap(lambda e, s, turn: _TurnedExpert(self.env, turn).act(e, s))(
            pstate, states, self.turn)
        acts = jnp.where(self.still[:, None], self.home, acts)
        return pstate, acts, {}


@pytest.fixture(scope="module")
def collected():
    cfg = defaults.sim_config()
    cfg.render, cfg.num_slots = False, 1  # the target alone: a smaller program to compile
    env = env_lib.GraspEnv(cfg)
    metas = [dict(object="bread", condition="basic", seed=s, grid_cell=c)
             for s, c in ((3, 7), (4, 12), (5, 18))]
    demos = [{"episode_metadata": m} for m in metas]
    policy = _Scripted(env, [TURN, 0.0, 0.0], [False, False, True])
    tok = lambda texts: np.zeros((len(texts), 4), np.int32)  # noqa: E731
    kept, summary = recovery.collect(env, policy, None, tok, demos, draws=1, timeout=TIMEOUT,
                                     progress=False)
    return kept, summary


@pytest.mark.slow
def test_branch_kinds_and_takeover(collected):
    """Off-yaw close -> branch at the grasp, the expert starts over (opens, regrasps, lifts);
    on-point close -> LIFT with the hand kept closed; no grasp -> branch at the timeout. Every
    continuation succeeds and is kept, starting from the branch state, not from home."""
    kept, summary = collected
    rows = summary["episodes"]
    print(rows)
    assert [r["branch"] for r in rows] == ["grasp", "grasp", "timeout"]
    assert [r["takeover"] for r in rows] == ["approach", "lift", "approach"]
    assert rows[0]["yaw_error_rad"] > 0.15 and rows[1]["yaw_error_rad"] < 0.05
    assert rows[2]["policy_steps"] == TIMEOUT and 0 < rows[0]["policy_steps"] < TIMEOUT
    assert summary["branches"] == {"none": 0, "grasp": 2, "timeout": 1}
    assert summary["kept"] == 3 and all(r["kept"] for r in rows)
    regrasp, lift, late = kept
    home_ee = late["ee_pos"][0]  # the still arm: home, at the branch
    for ep in (regrasp, lift):
        assert ep["is_first"][0] and ep["reward"][-1] == 1.0
        assert np.linalg.norm(ep["ee_pos"][0] - home_ee) > 0.1   # at the object, not home
        assert ep["gripper_closed"][0]                             # the policy had closed
    g = regrasp["action"][:, -1]
    assert g[0] == 0.0 and g[-1] == 1.0 and np.count_nonzero(np.diff(g)) == 1  # opens, regrasps
    assert (lift["action"][:, -1] == 1.0).all()                     # never opens
    assert len(lift["action"]) < len(regrasp["action"])
    assert late["action"][0, -1] == 0.0 and late["action"][-1, -1] == 1.0
    assert regrasp["episode_metadata"] == dict(object="bread", condition="basic", seed=3,
                                               grid_cell=7)


def test_write_augmented_splits(tmp_path):
    """train = demos + recovery (statistics from it), val as given, demos = the demos alone."""
    from tests.synthetic import rlds_episode
    eps = [rlds_episode(i) for i in range(5)]
    recovery.write_augmented(eps[:2], eps[2:3], eps[3:], str(tmp_path), "aug")
    sizes = {s: len(rlds.load_dataset(str(tmp_path), "aug", s)) for s in ("train", "val",
                                                                           "demos")}
    assert sizes == {"train": 4, "val": 1, "demos": 2}
    demos = rlds.load_dataset(str(tmp_path), "aug", "demos")
    np.testing.assert_array_equal(demos[1]["action"], eps[1]["action"])
    train = rlds.load_dataset(str(tmp_path), "aug", "train")
    assert train.stats["split"] == "train"
    with pytest.raises(FileExistsError):
        recovery.write_augmented(eps[:2], [], eps[3:], str(tmp_path), "aug")
    assert len(rlds.load_dataset(str(tmp_path), "aug", "train")) == 4  # untouched


def test_bad_arguments():
    cfg = defaults.sim_config()
    cfg.render = False
    env = env_lib.GraspEnv(cfg)
    with pytest.raises(ValueError, match="draws"):
        recovery.collect(env, None, None, None, [], draws=0)
    with pytest.raises(ValueError, match="timeout"):
        recovery.collect(env, None, None, lambda t: np.zeros((len(t), 2), np.int32),
                         [{"episode_metadata": dict(object="bread", condition="basic", seed=0,
                                                    grid_cell=0)}], timeout=500)
