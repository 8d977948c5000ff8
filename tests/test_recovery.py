"""posa_jax.recovery: the branch rule, the expert's takeover and the augmented dataset.

The "policy" is scripted so that each branch and takeover happens on purpose, in MJX (no
rendering): env 0 is the expert aiming 2.5 cm above the grasp point (the pads pinch the bread's
top edge: it slips when lifted), env 1 the expert with its grasp yaw turned by 0.35 rad (a
grasp off the grasp yaw that still holds), env 2 holds the home pose with the hand open (never
grasps)."""

import posa_jax  # noqa: F401  (XLA CPU flag before jax)

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from posa_jax import recovery
from posa_jax.data import rlds
from posa_jax.sim import assets, defaults, env as env_lib, expert as expert_lib

TURN, RAISE = 0.35, 0.025
TIMEOUT = 100


class _OffExpert(expert_lib.Expert):
    def __init__(self, env, turn, rise):
        super().__init__(env)
        self.turn, self.rise = turn, rise

    def grasp_pose(self, state):
        point, yaw = super().grasp_pose(state)
        return point.at[2].add(self.rise), yaw + self.turn


class _Scripted:
    """Per env b: the expert aiming ``turn[b]`` off the grasp yaw and ``rise[b]`` above the
    grasp point, or (``still[b]``) holding home."""

    def __init__(self, env, turn, rise, still):
        self.env, self.turn, self.still = env, jnp.asarray(turn), jnp.asarray(still)
        self.rise = jnp.asarray(rise)
        self.home = jnp.concatenate([jnp.zeros(9), jnp.asarray(assets.HOME_QPOS, jnp.float32),
                                     jnp.zeros(1)]).astype(jnp.float32)

    def init(self, params, rng, states, tokens):
        keys = jax.random.split(rng, tokens.shape[0])
        return jax.vmap(expert_lib.Expert(self.env).init)(keys, states)

    def act(self, params, pstate, states, t, rng):
        acts, pstate = jax.vmap(lambda e, s, turn, rise: _OffExpert(self.env, turn, rise).act(
            e, s))(pstate, states, self.turn, self.rise)
        acts = jnp.where(self.still[:, None], self.home, acts)
        return pstate, acts, {}


@pytest.fixture(scope="module")
def collected():
    cfg = defaults.sim_config()
    cfg.render, cfg.num_slots = False, 1  # the target alone: a smaller program to compile
    env = env_lib.GraspEnv(cfg)
    metas = [dict(object="bread", condition="basic", seed=s, grid_cell=c)
             for s, c in ((3, 7), (3, 7), (5, 18))]
    demos = [{"episode_metadata": m} for m in metas]
    policy = _Scripted(env, [0.0, TURN, 0.0], [RAISE, 0.0, 0.0], [False, False, True])
    tok = lambda texts: np.zeros((len(texts), 4), np.int32)  # noqa: E731
    kept, summary = recovery.collect(env, policy, None, tok, demos, draws=1, timeout=TIMEOUT,
                                     progress=False)
    return kept, summary


@pytest.mark.slow
def test_branch_kinds_and_takeover(collected):
    """A grasp whose lift slips -> the expert starts over (opens, regrasps, lifts); a grasp
    off the yaw that holds -> LIFT with the hand kept closed; no grasp -> branch at the
    timeout. Every continuation succeeds and is kept, starting from the branch state."""
    kept, summary = collected
    rows = summary["episodes"]
    assert [r["branch"] for r in rows] == ["grasp", "grasp", "timeout"]
    assert [r["takeover"] for r in rows] == ["approach", "lift", "approach"]
    assert rows[1]["yaw_error_rad"] > 0.15 and rows[0]["yaw_error_rad"] < 0.05
    assert rows[0]["z_error_m"] > 0.015 and abs(rows[1]["z_error_m"]) < 0.01  # pinched high
    assert rows[2]["policy_steps"] == TIMEOUT and 0 < rows[0]["policy_steps"] < TIMEOUT
    assert summary["branches"] == {"none": 0, "grasp": 2, "timeout": 1, "start": 0}
    assert summary["kept"] == 3 and summary["takeover_lift"] == 1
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


def test_control_is_the_expert_from_the_start(collected):
    """policy None: plain expert demos of the same scenes, from home (5 of them: the batch
    of the continuation above, so its compiled program is reused)."""
    cfg = defaults.sim_config()
    cfg.render, cfg.num_slots = False, 1
    env = env_lib.GraspEnv(cfg)
    demos = [{"episode_metadata": dict(object="bread", condition="basic", seed=5,
                                       grid_cell=18)}] * 5
    kept, summary = recovery.collect(env, None, None, lambda t: np.zeros((len(t), 4), np.int32),
                                     demos, progress=False)
    assert summary["branches"]["start"] == 5 and summary["kept_after_start"] == 5
    for ep in kept:
        assert np.linalg.norm(ep["ee_pos"][0] - collected[0][2]["ee_pos"][0]) < 0.05
        assert len(ep["action"]) > 50 and not ep["gripper_closed"][0]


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
