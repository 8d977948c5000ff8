"""Shared test setup: import posa_jax first so its XLA CPU flag is set before JAX starts."""

import posa_jax  # noqa: F401  (sets XLA_FLAGS for MJX on CPU)
