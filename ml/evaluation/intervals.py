"""Confidence intervals of success rates (imports nothing heavy: the API's comparison table uses them)."""

from __future__ import annotations

import math
import operator
from statistics import NormalDist


def wilson_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval (low, high) for a success rate of `successes` out of `n` trials; (0, 1) when n == 0."""
    successes, n = operator.index(successes), operator.index(n)
    if n < 0 or successes < 0:
        raise ValueError(f"successes and n must be non-negative, got successes={successes}, n={n}")
    if successes > n:
        raise ValueError(f"successes ({successes}) cannot exceed the number of trials n ({n})")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie strictly between 0 and 1, got {confidence}")
    if n == 0:
        return (0.0, 1.0)
    z = NormalDist().inv_cdf(0.5 + confidence / 2.0)
    p = successes / n
    denom = 1.0 + z**2 / n
    centre = (p + z**2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z**2 / (4 * n**2)) / denom
    # At 0/n and n/n the bound is exactly 0 or 1; rounding would otherwise leave it a hair off.
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == n else min(1.0, centre + half)
    return (low, high)
