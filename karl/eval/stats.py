"""Small statistics for evaluation tables: Wilson intervals, NaN-safe percentiles, JSON-safe values.

A rate from n episodes is only as good as its interval: with k successes the Wilson score
interval (z = 1.96 for 95 %) is

    centre = (p̂ + z²/2n) / (1 + z²/n),   half = z √(p̂(1−p̂)/n + z²/4n²) / (1 + z²/n),

with p̂ = k/n.  Unlike p̂ ± z√(p̂(1−p̂)/n) it stays inside [0, 1] and is not empty at k = 0 or
k = n (k = 0, n = 10 gives [0, 0.2775]; k = 5, n = 10 gives [0.2366, 0.7634]).

JSON has no NaN or infinity (Python's ``json`` writes the non-standard ``NaN``, which other readers
reject): every table passes through :func:`json_safe`, which turns non-finite floats into
``None`` (``null``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["json_safe", "percentiles", "wilson_interval"]


def wilson_interval(k, n, z: float = 1.96, *, percent: bool = False):
    """Wilson score interval ``(lo, hi)`` of the rate ``k / n``: fractions in [0, 1], or percent
    (0–100) with ``percent=True``; ``z`` = 1.96 gives 95 %.

    Scalars ``k``, ``n`` (integers, 0 ≤ k ≤ n) give two floats, or ``(None, None)`` when ``n = 0``
    (no episodes: no interval; JSON-safe).  Arrays (broadcast together) give two float arrays, NaN
    where ``n = 0`` — pass results through :func:`json_safe` before writing JSON.
    """
    k_a, n_a = np.asarray(k, float), np.asarray(n, float)
    if np.any(k_a < 0) or np.any(k_a > n_a) or np.any(n_a < 0):
        raise ValueError(f"need 0 ≤ k ≤ n (got k={k}, n={n})")
    scale = 100.0 if percent else 1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        p = k_a / n_a
        z2 = z * z
        d = 1.0 + z2 / n_a
        centre = (p + z2 / (2.0 * n_a)) / d
        half = z * np.sqrt(p * (1.0 - p) / n_a + z2 / (4.0 * n_a * n_a)) / d
        lo = np.where(n_a > 0, np.maximum(0.0, centre - half), np.nan) * scale
        hi = np.where(n_a > 0, np.minimum(1.0, centre + half), np.nan) * scale
    if lo.ndim == 0:
        if not n_a > 0:
            return None, None
        return float(lo), float(hi)
    return lo, hi


def percentiles(x, qs: Sequence[float] = (50, 95, 100)) -> tuple[float | None, ...]:
    """Percentiles ``qs`` (0–100) of the finite values of ``x`` (NaN and ±inf ignored); ``None`` for
    each when there are none."""
    a = np.asarray(x, float).ravel()
    a = a[np.isfinite(a)]
    if a.size == 0:
        return tuple(None for _ in qs)
    return tuple(float(v) for v in np.percentile(a, list(qs)))


def json_safe(obj: Any) -> Any:
    """``obj`` with every non-finite float (NaN, ±inf) replaced by ``None``, recursively through
    dicts, lists, tuples and numpy arrays; numpy scalars and arrays become Python numbers and
    lists; tuples become lists.  Other values are returned unchanged."""
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, np.generic):
        return json_safe(obj.item())
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, Mapping):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj
