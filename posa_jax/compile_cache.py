"""JAX's persistent compilation cache for the command-line tools.

The train step, the policy call, the MJX rollout and the parameter init each take tens of
seconds to compile (``configs/sim_grasp.py``'s train step: about 70 s on an H100 host, 78 s on
a 2-core CPU). With the
cache on, a second process on the same machine with the same shapes (resuming a run, evaluating
what was just trained, the next test) loads them instead. ``enable()`` turns it on in
``$JAX_COMPILATION_CACHE_DIR`` when that is set (the user's choice wins), else in
``~/.cache/posa_jax/xla``; ``POSA_COMPILATION_CACHE=0`` leaves JAX's default (off).

``CompileClock`` adds up, from JAX's own monitoring events, where a process's compile time
went: tracing, lowering to MLIR, XLA's backend compiles (and how many), and the programs
loaded from the cache instead (and how long their loads took).
"""

from __future__ import annotations

import collections
import os

import jax
from jax import monitoring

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


# JAX's monitoring event -> CompileClock field
_DURATIONS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace_s",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
    "/jax/core/compile/backend_compile_duration": "backend_compile_s",
    "/jax/compilation_cache/cache_retrieval_time_sec": "cache_load_s",
}
_COUNTS = {
    "/jax/compilation_cache/cache_hits": "cache_hits",
    "/jax/compilation_cache/cache_misses": "cache_misses",
}


class CompileClock:
    """Compile-time totals since ``start()`` (``read()``: a dict of seconds and counts).

    ``backend_compile_s`` counts XLA's compiles and, with the persistent cache on, its loads
    too (JAX times both as the backend step); ``cache_load_s`` is the loads' share of it, so
    ``backend_compile_s - cache_load_s`` is the real compiling."""

    _totals: collections.Counter = collections.Counter()
    _registered = False

    @classmethod
    def start(cls) -> dict:
        if not cls._registered:
            monitoring.register_event_duration_secs_listener(cls._on_duration)
            monitoring.register_event_listener(cls._on_event)
            cls._registered = True
        return cls.read()

    @classmethod
    def _on_duration(cls, event: str, duration: float, **_) -> None:
        if event in _DURATIONS:
            cls._totals[_DURATIONS[event]] += float(duration)
            if event == "/jax/core/compile/backend_compile_duration":
                cls._totals["backend_programs"] += 1

    @classmethod
    def _on_event(cls, event: str, **_) -> None:
        if event in _COUNTS:
            cls._totals[_COUNTS[event]] += 1

    @classmethod
    def read(cls, since: dict | None = None) -> dict:
        """The totals so far, or their growth since an earlier ``read()``."""
        keys = list(_DURATIONS.values()) + ["backend_programs"] + list(_COUNTS.values())
        out = {k: cls._totals.get(k, 0) for k in keys}
        if since:
            out = {k: v - since.get(k, 0) for k, v in out.items()}
        return {k: round(v, 3) if isinstance(v, float) else int(v) for k, v in out.items()}
