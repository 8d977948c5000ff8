"""Where a result came from: the device, the library versions and the commit.

Every results file (benchmarks, evaluations, tables) records ``provenance()`` so a number can be
traced to the card and code that produced it. On a machine without the repository's ``.git``
(a copied working tree) the commit comes from ``$POSA_COMMIT``, which wins when set.
"""

from __future__ import annotations

import os
import platform
import subprocess
from importlib import metadata

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_PACKAGES = ("jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "mujoco", "mujoco-mjx",
             "tensorflow-datasets", "transformers", "torch")


def git_commit() -> str:
    """``$POSA_COMMIT`` when set (a copied tree's .git may be stale), else HEAD's hash with
    ``-dirty`` when tracked files changed."""
    if os.environ.get("POSA_COMMIT"):
        return os.environ["POSA_COMMIT"]
    try:
        run = lambda *a: subprocess.run(["git", *a], cwd=_ROOT, capture_output=True, text=True,  # noqa: E731
                                        timeout=10)
        head = run("rev-parse", "HEAD")
        sha = head.stdout.strip()
        if head.returncode == 0 and len(sha) == 40:
            dirty = run("status", "--porcelain", "--untracked-files=no").stdout.strip()
            return sha + ("-dirty" if dirty else "")
    except Exception:  # noqa: BLE001 - no git binary
        pass
    return "unknown"


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return out


def provenance() -> dict:
    """``{"device", "num_devices", "backend", "versions", "commit"}`` for a results file."""
    import jax

    dev = jax.devices()[0]
    return dict(device=dev.device_kind, num_devices=jax.device_count(),
                backend=jax.default_backend(), versions=versions(), commit=git_commit())
