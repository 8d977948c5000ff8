"""The one scan over control steps that every rollout is: an actor, the env, a recorder.

    states, actor, memo, traj = rollout.run(env, act, states, actor, num_steps, record)

For B envs at once (the env's ``step`` is vmapped here):
  act(actor, states, t) -> (actor, action [B, A], info)     the expert, a learned policy, ...
  record(memo, states, action, next_states, info, t) -> (memo, out)
                                                             what a step leaves in ``traj``
``traj`` stacks each step's ``out`` along a new leading axis [T, B, ...]; ``memo`` is the
recorder's own carry (None for the stateless ones, ``record_with`` wraps those), for recorders
that follow something across steps (``posa_jax.recovery``'s branch points). ``states`` at
step t are the states the action was computed from, ``next_states`` the states after it.

Users: the scripted experts (``sim.expert``, ``sim.expert_multi``), demo generation through
them, the closed-loop evaluation (``posa_jax.evaluate``), the task evaluation
(``posa_jax.task_eval``) and the recovery demos (``posa_jax.recovery``); ``run_policy`` runs
a policy of the ``posa_jax.policies`` contract for the last three.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp


def run(env, act: Callable, states, actor, num_steps: int, record: Callable | None = None,
        memo: Any = None):
    """(final states, final actor, final memo, traj) of ``num_steps`` steps in one lax.scan."""
    record = record or (lambda m, *_: (m, {}))

    def one_step(carry, t):
        st, ac, mm = carry
        ac, action, info = act(ac, st, t)
        nst = jax.vmap(env.step)(st, action)
        mm, out = record(mm, st, action, nst, info, t)
        return (nst, ac, mm), out

    (st, ac, mm), traj = jax.lax.scan(one_step, (states, actor, memo),
                                      jnp.arange(num_steps, dtype=jnp.int32))
    return st, ac, mm, traj


def record_with(fn: Callable) -> Callable:
    """A stateless recorder fn(states, action, next_states, info, t) -> out as ``run`` takes it."""
    return lambda memo, *args: (memo, fn(*args))


def run_policy(env, policy, params, states, tokens, rng, num_steps: int,
               record: Callable | None = None, memo: Any = None):
    """``run`` with a ``posa_jax.policies`` policy as the actor: its state starts as
    ``policy.init(params, k0, states, tokens)`` (k0 split off ``rng`` first), and each step
    splits the rest of the key and calls ``policy.act(params, state, states, t, key)``."""
    def act(actor, st, t):
        ps, key = actor
        key, k = jax.random.split(key)
        ps, action, info = policy.act(params, ps, st, t, k)
        return (ps, key), action, info

    k0, rng = jax.random.split(rng)
    actor = (policy.init(params, k0, states, tokens), rng)
    return run(env, act, states, actor, num_steps, record, memo)


def expert_actor(expert) -> Callable:
    """``act`` of a scripted expert (``sim.expert.Expert``, ``sim.expert_multi.PlanExpert``),
    vmapped over the envs; the actor is its batched state, and ``info`` holds the state after
    the step's decision (its phase is what the rollouts record)."""
    def act(est, states, t):
        del t
        action, est = jax.vmap(expert.act)(est, states)
        return est, action, est
    return act
