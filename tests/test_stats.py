"""stats.median is np.median, bit for bit, on what the per-frame code gives it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vehicle_nlos.stats import median


@pytest.mark.parametrize("dtype", [np.float64, np.float32, np.int64, np.int32])
@pytest.mark.parametrize("n", [1, 2, 3, 4, 44, 45, 360, 8191, 8192])
def test_median_is_numpys_bit_for_bit(dtype, n):
    rng = np.random.default_rng(n)
    for _ in range(20):
        a = (rng.normal(size=n) * 100).astype(dtype)
        a[rng.integers(0, n, size=n // 3)] = a[0]  # ties
        assert median(a) == float(np.median(a))
        assert isinstance(median(a), float)


def test_median_of_nan_inf_and_empty_as_numpy():
    assert math.isnan(median(np.array([1.0, np.nan, 3.0])))
    assert median(np.array([1.0, np.inf, 3.0])) == 3.0
    assert median(np.array([-np.inf, np.inf, 0.0, 1.0])) == 0.5
    assert math.isnan(median(np.array([], np.float64)))
    assert median(np.arange(12.0).reshape(3, 4)) == 5.5  # flattened, as np.median without an axis
