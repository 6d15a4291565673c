"""Small statistics for evaluation tables: Wilson intervals and NaN-safe percentiles.

A rate from n episodes is only as good as its interval: with k successes the 95 % Wilson score
interval is

    centre = (p̂ + z²/2n) / (1 + z²/n),   half = z √(p̂(1−p̂)/n + z²/4n²) / (1 + z²/n),

with p̂ = k/n and z = 1.96.  Unlike p̂ ± z√(p̂(1−p̂)/n) it stays inside [0, 1] and is not empty at
k = 0 or k = n (e.g. k = 0, n = 10 gives [0, 0.278]).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float | None, float | None]:
    """95 % (default ``z``) Wilson interval of the rate ``k / n`` as fractions in [0, 1];
    ``(None, None)`` when ``n = 0`` (JSON-safe: no NaN)."""
    if n <= 0:
        return None, None
    if not 0 <= k <= n:
        raise ValueError(f"need 0 ≤ k ≤ n (got k={k}, n={n})")
    p = k / n
    d = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / d
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, centre - half), min(1.0, centre + half)


def percentiles(x: np.ndarray, qs: Sequence[float]) -> tuple[float | None, ...]:
    """Percentiles ``qs`` (0–100) of the finite values of ``x``; None for each when there are none."""
    a = np.asarray(x, float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return tuple(None for _ in qs)
    return tuple(float(v) for v in np.percentile(a, list(qs)))
