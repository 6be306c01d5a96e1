"""Confidence intervals of the tables and of the experts' success rates."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

Z95 = 1.959963984540054


def wilson(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval (lo, hi) of a success rate; (0, 1) when n == 0."""
    if n < 0 or not 0 <= successes <= n:
        raise ValueError(f"need 0 <= successes <= n, got successes={successes}, n={n}")
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def mean_ci(values: Sequence[float], z: float = Z95) -> tuple[float, float, float]:
    """(mean, lo, hi) with mean +- z standard errors (ddof=1); the interval is the mean itself for
    one value. Raises on an empty list."""
    v = np.asarray(values, np.float64)
    if v.size == 0:
        raise ValueError("mean_ci of no values")
    mean = float(v.mean())
    half = float(z * v.std(ddof=1) / math.sqrt(v.size)) if v.size > 1 else 0.0
    return mean, mean - half, mean + half
