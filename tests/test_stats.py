"""posa_jax.stats: the Wilson interval in closed form."""

import pytest

from posa_jax.stats import wilson


def test_wilson_interval_closed_form():
    lo, hi = wilson(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-3) and hi == pytest.approx(0.9433, abs=1e-3)
    assert wilson(0, 20)[0] == 0.0 and wilson(20, 20)[1] == 1.0
    for n in (3, 83, 88, 276):   # exact ends where the formula rounds (0 of 83: 3.5e-18)
        assert wilson(0, n)[0] == 0.0 and wilson(n, n)[1] == 1.0
