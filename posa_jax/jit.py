"""``nn_jit``: ``jax.jit`` for programs with no MJX in them (a train step, a validation loss, a
policy call, a parameter init), compiled with ``posa_jax.nn_compiler_options()``: on the CPU the
fusion emitters that MJX needs off are on again for these, which compiles the quickstart's train
step about 2.5x faster and runs it about 15% faster. A program that steps MJX (an evaluation
rollout, an expert rollout) uses plain ``jax.jit``."""

from __future__ import annotations

import jax

from posa_jax import nn_compiler_options


def nn_jit(fn=None, **kwargs):
    """``jax.jit(fn, compiler_options=nn_compiler_options(), **kwargs)``; usable as a decorator.
    A ``compiler_options`` of the caller's is merged over these. Off the CPU backend nothing is
    added."""
    if fn is None:
        return lambda f: nn_jit(f, **kwargs)
    ours = nn_compiler_options() if jax.default_backend() == "cpu" else {}
    options = {**ours, **(kwargs.pop("compiler_options", None) or {})}
    return jax.jit(fn, compiler_options=options or None, **kwargs)
