"""Innovation-driven fading memory: the adaptive variant (beyond KARL).

KARL's EKF "update size cannot be tuned for different object speeds" (paper §V-D): with a fixed Q
the filter is either smooth and slow to follow a speed change, or quick and noisy.  Scaling Q
itself reacts slowly (Q only adds ``q dt`` of velocity variance per step), so the adaptation here
inflates the whole propagated covariance instead — a fading-memory filter whose fading factor is
driven by the normalised innovation squared (NIS), in the spirit of strong-tracking filters::

    ν  = min(yᵀ S⁻¹ y, max_nis) / 6          (E[ν] = 1 for a consistent filter)
    e ← (1 − α) e + α ν                       (after every fresh measurement, accepted or gated)
    λ  = clip(e / nis_threshold, 1, max_fading)
    P⁻ = λ F P Fᵀ + Q                         (next prediction)

On steady motion ``e`` stays near 1, λ = 1 and the filter is the fixed one.  A manoeuvre that the
constant-velocity model misses raises ν for a few steps; P (and the velocity uncertainty in it)
grows geometrically, the gain grows and the velocity estimate catches up within a few steps; the
innovations shrink and λ returns to 1.  Rejected measurements count (capped), so a persistent
disagreement opens the filter up instead of being ignored.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from karl.estimation.config import AdaptiveConfig
from karl.estimation.model import DIM_Z


def update_nis_average(ema: ArrayLike, d2: ArrayLike, used: ArrayLike, cfg: AdaptiveConfig) -> NDArray[np.float64]:
    """New smoothed normalised innovation ``e`` (1) from the previous ``ema`` and this step's ``d2``.

    ``d2`` = ``yᵀ S⁻¹ y`` of this step's fresh measurement (NaN counts as ``max_nis``); only entries
    with ``used`` True change.  Shapes broadcast.
    """
    ema = np.asarray(ema, dtype=float)
    d2 = np.nan_to_num(np.asarray(d2, dtype=float), nan=cfg.max_nis, posinf=cfg.max_nis)
    nu = np.minimum(d2, cfg.max_nis) / DIM_Z
    new = (1.0 - cfg.ema_alpha) * ema + cfg.ema_alpha * nu
    return np.where(np.asarray(used, dtype=bool), new, ema)


def fading_factor(ema: ArrayLike, cfg: AdaptiveConfig) -> NDArray[np.float64]:
    """Fading factor λ (1) for the next prediction: ``clip(e / nis_threshold, 1, max_fading)``; 1 when off."""
    ema = np.asarray(ema, dtype=float)
    if not cfg.enabled:
        return np.ones_like(ema)
    return np.clip(ema / cfg.nis_threshold, 1.0, cfg.max_fading)
