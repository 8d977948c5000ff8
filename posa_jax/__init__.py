"""posa-jax: PosA-VLA (pose-conditioned anchor attention) in pure JAX, and its MJX world.

Importing the package sets one XLA flag on the CPU backend: XLA's CPU fusion emitters make
MuJoCo MJX about three orders of magnitude slower (measured on 2-core CPUs, jax 0.9-0.10), so
``--xla_cpu_use_fusion_emitters=false`` is appended to ``XLA_FLAGS`` unless the user already set
that flag, for jaxlib older than 0.11 (which removed it). The flag only affects the CPU backend
and must be set before the backend starts.

The flag costs the neural programs, though: the quickstart's train step compiles in about 75 s
with it and 25-30 s without, and runs about 15% slower (2-core CPU, jax 0.9.2). Programs with
no MJX in them (a train step, a validation loss, a policy call) are therefore compiled with the
emitters back on through ``nn_compiler_options()`` (``posa_jax.jit.nn_jit``); an MJX rollout
keeps the process-wide flag.
"""

import importlib.metadata as _metadata
import os as _os


def _jaxlib_version() -> tuple[int, ...]:
    try:
        return tuple(int(p) for p in _metadata.version("jaxlib").split(".")[:2])
    except (_metadata.PackageNotFoundError, ValueError):
        return (0, 0)


_FLAG = "--xla_cpu_use_fusion_emitters"
# jaxlib >= 0.11 no longer knows the flag (and aborts on unknown XLA flags).
if _FLAG not in _os.environ.get("XLA_FLAGS", "") and _jaxlib_version() < (0, 11):
    _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "") + f" {_FLAG}=false").strip()


def nn_compiler_options() -> dict:
    """Per-compile XLA options for a program without MJX in it: the CPU fusion emitters on again
    where the flag above switched them off process-wide; empty otherwise (a user's own
    ``XLA_FLAGS`` choice of ``=true`` needs no override). ``nn_jit`` passes them on the CPU
    backend only."""
    if _FLAG + "=false" in _os.environ.get("XLA_FLAGS", "") and _jaxlib_version() < (0, 11):
        return {_FLAG[2:]: True}
    return {}


__version__ = "0.1.0"
