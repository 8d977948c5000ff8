"""JAX's persistent compilation cache for the command-line tools.

The train step, the policy call, the MJX rollout and the parameter init each take tens of
seconds to compile (``configs/sim_grasp.py``'s train step: about 70 s on an H100 host, 78 s on
a 2-core CPU). With the
cache on, a second process on the same machine with the same shapes (resuming a run, evaluating
what was just trained, the next test) loads them instead. ``enable()`` turns it on in
``$JAX_COMPILATION_CACHE_DIR`` when that is set (the user's choice wins), else in
``~/.cache/posa_jax/xla``; ``POSA_COMPILATION_CACHE=0`` leaves JAX's default (off).
"""

from __future__ import annotations

import os

import jax

DEFAULT_DIR = os.path.join("~", ".cache", "posa_jax", "xla")


def cache_dir() -> str | None:
    """Where ``enable()`` puts the cache, or None when it is switched off."""
    if os.environ.get("POSA_COMPILATION_CACHE", "1").strip().lower() in ("0", "false", "off"):
        return None
    return os.path.expanduser(os.environ.get("JAX_COMPILATION_CACHE_DIR") or DEFAULT_DIR)


def enable(min_compile_seconds: float = 1.0) -> str | None:
    """Turns the cache on for programs that took at least ``min_compile_seconds`` to compile;
    returns its folder (None: off). Safe to call more than once."""
    path = cache_dir()
    if path is None:
        return None
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float(min_compile_seconds))
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path
