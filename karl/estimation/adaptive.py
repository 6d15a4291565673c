"""Innovation-based adaptation of the process-noise scale (beyond KARL).

KARL's EKF "update size cannot be tuned for different object speeds" (paper §V-D): with a fixed Q
the filter is either smooth and slow to follow a speed change, or fast and noisy.  Here the
normalised innovation squared (NIS) of every fresh pose drives a scale on Q::

    ν  = min(yᵀ S⁻¹ y, gate) / 6            (E[ν] = 1 for a consistent filter)
    e ← (1 − α) e + α ν
    Q_eff = clip(e, scale_min, scale_max) · Q

A manoeuvre that the constant-velocity model misses raises ν, Q grows, the gain grows and the
velocity estimate catches up; on steady motion ``e ≈ 1`` and the filter is the fixed one.  Rejected
measurements count with their NIS capped at the gate, so a persistent disagreement also opens the
filter up instead of being ignored forever.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from karl.estimation.config import AdaptiveConfig
from karl.estimation.model import DIM_Z


def update_nis_average(
    ema: ArrayLike, d2: ArrayLike, gate: float, used: ArrayLike, cfg: AdaptiveConfig
) -> NDArray[np.float64]:
    """New smoothed normalised innovation ``e`` (1) from the previous ``ema`` and this step's ``d2``.

    ``d2`` = ``yᵀ S⁻¹ y`` of this step's fresh measurement (any value where ``used`` is False),
    ``gate`` the χ²(6) gate; only entries with ``used`` True change.  Shapes broadcast.
    """
    ema = np.asarray(ema, dtype=float)
    nu = np.minimum(np.nan_to_num(np.asarray(d2, dtype=float), nan=gate, posinf=gate), gate) / DIM_Z
    new = (1.0 - cfg.ema_alpha) * ema + cfg.ema_alpha * nu
    return np.where(np.asarray(used, dtype=bool), new, ema)


def q_scale(ema: ArrayLike, cfg: AdaptiveConfig) -> NDArray[np.float64]:
    """Scale (1) applied to Q: ``clip(ema, scale_min, scale_max)``, or 1 when adaptation is off."""
    if not cfg.enabled:
        return np.ones_like(np.asarray(ema, dtype=float))
    return np.clip(np.asarray(ema, dtype=float), cfg.scale_min, cfg.scale_max)
