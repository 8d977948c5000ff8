"""Intervals for success counts: one place for the Wilson interval that every table quotes."""

from __future__ import annotations

import numpy as np


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion k / n; its bound is exactly 0 at
    k = 0 and exactly 1 at k = n (where the formula's float rounding can miss them)."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (0.0 if k == 0 else float(max(0.0, mid - half)),
            1.0 if k == n else float(min(1.0, mid + half)))
