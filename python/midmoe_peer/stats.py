"""Success rates and their 95% Wilson intervals, as `eval::success::wilson_interval` has them.

The peer's and the runtime's success rates are compared by whether these intervals overlap,
so both must be computed the same way (same z, same clamping, [0, 1] for no trials).
"""
from __future__ import annotations

import math

Z95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of `successes` in `n` trials; (0, 1) when n is 0."""
    if n < 0 or successes < 0:
        raise ValueError(f"wilson_interval({successes}, {n}): counts must be >= 0")
    if n == 0:
        return (0.0, 1.0)
    k = float(min(successes, n))
    p = k / n
    z2 = z * z
    centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n)
    half = z / (1.0 + z2 / n) * math.sqrt(p * (1.0 - p) / n + z2 / (4.0 * n * n))
    return (max(centre - half, 0.0), min(centre + half, 1.0))


def intervals_overlap(a: tuple[float, float], b: tuple[float, float]) -> bool:
    """Whether two closed intervals share a point."""
    return a[0] <= b[1] and b[0] <= a[1]
