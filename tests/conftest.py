"""Shared test setup: import posa_jax first so its XLA CPU flag is set before JAX starts, and
pick MuJoCo's off-screen GL backend before anything imports mujoco."""

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")

import posa_jax  # noqa: E402,F401  (sets XLA_FLAGS for MJX on CPU)
