"""`median`: np.median of a 1-D array, bit for bit, at a fraction of its cost on small arrays.

The per-frame code takes ~12 medians a frame (the noise estimates, the detector's null
scales and threshold, the stabiliser's gain match), most of them of 45-360 values. There
np.median spends more on its generality (axis handling, its NaN check, np.mean of the
middle pair) than on the partition: ~20 us a call against ~3 us for the partition alone.
"""

from __future__ import annotations

import math

import numpy as np

CHI2_1_MEDIAN = 0.45493642311957283  # median of a chi-square variable with 1 degree of freedom


def median(x: np.ndarray) -> float:
    """The median of ``x`` (flattened) as ``float(np.median(x))`` gives it: NaN when ``x`` is empty or holds a NaN."""
    a = np.asarray(x).ravel()
    n = a.size
    if n == 0 or (a.dtype.kind in "fc" and np.isnan(a).any()):
        return math.nan
    k = n // 2
    if n % 2:
        return float(np.partition(a, k)[k])
    p = np.partition(a, (k - 1, k))
    return float((p[k - 1] + p[k]) / 2)  # in the array's dtype, as np.mean of the middle pair
