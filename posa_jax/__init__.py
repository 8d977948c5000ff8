"""posa-jax: PosA-VLA (pose-conditioned anchor attention) in pure JAX, and its MJX world.

Importing the package sets one XLA flag on the CPU backend: XLA's CPU fusion emitters make
MuJoCo MJX about three orders of magnitude slower (measured on 2-core CPUs, jax 0.9-0.10), so
``--xla_cpu_use_fusion_emitters=false`` is appended to ``XLA_FLAGS`` unless the user already set
that flag. The flag only affects the CPU backend and must be set before the backend starts.
"""

import os as _os

_FLAG = "--xla_cpu_use_fusion_emitters"
if _FLAG not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "") + f" {_FLAG}=false").strip()

__version__ = "0.1.0"
