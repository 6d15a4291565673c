"""State layout and model matrices shared by the single and the batched filter.

Nominal state (world frame, 13 numbers, array ``x`` of :class:`~karl.estimation.ekf.PoseEKF`)::

    x[0:3]   p_world_obj   object position, m
    x[3:7]   q_world_obj   object orientation world←obj, unit quaternion (w, x, y, z)
    x[7:10]  v_world       linear velocity, m/s
    x[10:13] w_world       angular velocity, rad/s, world frame

Error state (12-D, the space of the covariance ``P``)::

    dx[0:3]  δp   m        p_true = p + δp
    dx[3:6]  δθ   rad      q_true = exp(δθ) ⊗ q   (left / world-frame rotation vector)
    dx[6:9]  δv   m/s      v_true = v + δv
    dx[9:12] δω   rad/s    w_true = w + δω

Process model (constant velocity, step ``dt`` s)::

    p ← p + v dt,   q ← exp(w dt) ⊗ q,   v ← v,   w ← w

Error-state transition ``F`` (12×12), exact to first order in the error::

    δp' = δp + dt δv
    δθ' = R(w dt) δθ + dt J_l(w dt) δω
    δv' = δv,  δω' = δω

with ``R(φ)`` the rotation matrix of ``exp(φ)`` and ``J_l(φ)`` the left Jacobian of SO(3)
(``exp(φ + ε) ≈ exp(J_l(φ) ε) ⊗ exp(φ)``).

Process noise ``Q`` (12×12): white linear acceleration of power spectral density ``q_a`` (m²/s³)
and white angular acceleration of density ``q_α`` (rad²/s³), per axis, integrated over ``dt``::

    Q[p,p] = q_a dt³/3 I   Q[p,v] = q_a dt²/2 I   Q[v,v] = q_a dt I     (same for θ, ω with q_α)

Coasting prior (``[loss] max_speed``, ``excess_speed_tau``, ``bound_to_workspace``; only for filters that
fused no fresh pose since their last prediction; :func:`decay_excess_speed` before the step above,
:func:`clamp_to_box` after it)::

    s = |v|;  if s > v_max:  v ← v (v_max + (s − v_max) e^(−dt/τ)) / s        (a spike is transient)
    p ← clip(p, lower, upper);  v_i ← 0 where p_i sits on a face and v_i points out of the box

a projection of the mean onto what the task allows (the covariance is left as predicted, so the
belief stays at least as uncertain as the unconstrained one).

What the object did at the wall is not known while it is out of sight: it may have stopped there or turned
back.  With ``[loss] wall_turn_back = r`` (0 = stopped, as above) the belief on the axis ``i`` of a face the
mean crossed, by ``e`` m this step with velocity ``v_i`` pointing out, is the moment-matched mixture of the two
hypotheses, *stopped* (weight ``1 − r``: ``p_i = b``, ``v_i = 0``) and *turned back* (weight ``r``: mirrored,
``p_i = b ∓ e``, ``v_i = −v_i``)::

    p_i ← b ∓ r e;   v_i ← −r v_i;   C ← C + r (1 − r) [[e², e |v_i|], [e |v_i|, v_i²]]

with the spread between the two added to the translational covariance of every axis (the filters keep one
isotropic block ``C ⊗ I₃``), so the belief widens as fast as the two hypotheses part.

Measurement: pose ``z = (p_meas, q_meas)`` (``T_world_obj`` from perception); residual
``y = [p_meas − p, log(q_meas ⊗ q⁻¹)]`` (6,), Jacobian ``H = [I₆ 0]`` (6×12), noise
``R = diag(σ_p² I₃, σ_θ² I₃)`` (m², rad²).
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.common import Q_continuous_white_noise
from numpy.typing import NDArray
from scipy.stats import chi2

from karl.estimation.config import EKFConfig, InitConfig, NoiseConfig

#: Error-state slices.
SL_P = slice(0, 3)
SL_TH = slice(3, 6)
SL_V = slice(6, 9)
SL_W = slice(9, 12)
#: Error-state dimension and measurement dimension.
DIM_DX = 12
DIM_Z = 6

# Update status codes (``status`` arrays, ``last_status`` of the single filter).
STATUS_NONE = 0
"""No measurement and no stale re-use this step (predict only)."""
STATUS_ACCEPTED = 1
"""A fresh measurement passed the gate and was fused."""
STATUS_GATED = 2
"""A fresh measurement failed the Mahalanobis gate and was discarded."""
STATUS_INVALID = 3
"""The measurement had NaN/inf or a zero quaternion and was discarded (treated as no measurement)."""
STATUS_STALE = 4
"""No fresh measurement; the last accepted observation was re-used (``last_observation`` mode)."""
STATUS_REINIT = 5
"""The filter was (re)initialised at the measured pose (first pose, or persistent gate failures)."""

STATUS_NAMES = {
    STATUS_NONE: "none",
    STATUS_ACCEPTED: "accepted",
    STATUS_GATED: "gated",
    STATUS_INVALID: "invalid",
    STATUS_STALE: "stale",
    STATUS_REINIT: "reinit",
}

#: Below this rotation angle (rad) the SO(3) series expansions are used.
SMALL_ANGLE = 1e-4


def process_noise(dt: float, noise: NoiseConfig) -> NDArray[np.float64]:
    """Discrete process noise ``Q`` (12×12) for a step of ``dt`` s (units m², rad², m²/s², rad²/s²).

    Built with filterpy's ``Q_continuous_white_noise`` (constant-velocity blocks) for the
    translational ``(δp, δv)`` and rotational ``(δθ, δω)`` pairs.
    """
    Q = np.zeros((DIM_DX, DIM_DX))
    lin = Q_continuous_white_noise(2, dt, noise.accel_density, block_size=3, order_by_dim=False)
    ang = Q_continuous_white_noise(2, dt, noise.ang_accel_density, block_size=3, order_by_dim=False)
    ip = np.r_[0:3, 6:9]
    ia = np.r_[3:6, 9:12]
    Q[np.ix_(ip, ip)] = lin
    Q[np.ix_(ia, ia)] = ang
    return Q


def measurement_noise_diag(noise: NoiseConfig) -> NDArray[np.float64]:
    """Diagonal of ``R`` (6,): position variance m², rotation variance rad²."""
    return np.r_[np.full(3, noise.meas_pos_sigma**2), np.full(3, noise.meas_rot_sigma_rad**2)]


def initial_covariance(init: InitConfig) -> NDArray[np.float64]:
    """``P0`` (12×12) for a filter started from one pose measurement."""
    d = np.r_[
        np.full(3, init.pos_sigma**2),
        np.full(3, math.radians(init.rot_sigma_deg) ** 2),
        np.full(3, init.vel_sigma**2),
        np.full(3, math.radians(init.ang_vel_sigma_deg) ** 2),
    ]
    return np.diag(d)


def gate_threshold(cfg: EKFConfig, dof: int = DIM_Z) -> float:
    """χ²(dof) quantile at ``cfg.gating.chi2_level``: the largest accepted ``yᵀ S⁻¹ y``."""
    return float(chi2.ppf(cfg.gating.chi2_level, dof))


def so3_coeffs(theta: NDArray[np.float64] | float):
    """Coefficients ``A = sin θ/θ``, ``B = (1 − cos θ)/θ²``, ``C = (θ − sin θ)/θ³`` of ``R`` and ``J_l``.

    ``R(φ) = I + A K + B K²`` and ``J_l(φ) = I + B K + C K²`` with ``K = [φ]×``, ``θ = |φ|``.
    Series expansions below :data:`SMALL_ANGLE`.  Works on floats and arrays.
    """
    t = np.asarray(theta, dtype=float)
    small = t < SMALL_ANGLE
    ts = np.where(small, 1.0, t)
    t2 = t * t
    A = np.where(small, 1.0 - t2 / 6.0, np.sin(ts) / ts)
    B = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(ts)) / (ts * ts))
    C = np.where(small, 1.0 / 6.0 - t2 / 120.0, (ts - np.sin(ts)) / (ts * ts * ts))
    return A, B, C


def left_jacobian(phi: NDArray[np.float64]) -> NDArray[np.float64]:
    """Left Jacobian ``J_l(φ)`` of SO(3) for rotation vectors ``φ`` (rad), ``(..., 3) -> (..., 3, 3)``."""
    phi = np.asarray(phi, dtype=float)
    t2 = np.einsum("...i,...i->...", phi, phi)
    _, B, C = so3_coeffs(np.sqrt(t2))
    x, y, z = phi[..., 0], phi[..., 1], phi[..., 2]
    Bx, By, Bz = B * x, B * y, B * z
    Cx, Cy, Cz = C * x, C * y, C * z
    d = 1.0 - C * t2
    J = np.stack(
        [d + Cx * x, -Bz + Cx * y, By + Cx * z,
         Bz + Cy * x, d + Cy * y, -Bx + Cy * z,
         -By + Cz * x, Bx + Cz * y, d + Cz * z],
        -1,
    )
    return J.reshape(phi.shape[:-1] + (3, 3))


def rot_and_left_jacobian(phi: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``R(φ)`` and ``J_l(φ)`` for rotation vectors ``φ`` (rad), ``(..., 3) -> (..., 3, 3)`` each."""
    phi = np.asarray(phi, dtype=float)
    theta = np.linalg.norm(phi, axis=-1)
    A, B, C = so3_coeffs(theta)
    x, y, z = phi[..., 0], phi[..., 1], phi[..., 2]
    zero = np.zeros_like(x)
    K = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(phi.shape[:-1] + (3, 3))
    K2 = phi[..., :, None] * phi[..., None, :] - (theta**2)[..., None, None] * np.eye(3)
    eye = np.eye(3)
    R = eye + A[..., None, None] * K + B[..., None, None] * K2
    J = eye + B[..., None, None] * K + C[..., None, None] * K2
    return R, J


def decay_excess_speed(v: NDArray[np.float64], rows: NDArray[np.bool_], max_speed: float, tau: float,
                       dt: float) -> None:
    """In place on ``v`` (K, 3) m/s, world frame, for the rows ``rows`` (K,) bool: the speed above
    ``max_speed`` (m/s) decays by ``exp(-dt / tau)`` (``tau`` s), the direction kept."""
    if not np.isfinite(max_speed) or not rows.any():
        return
    s = np.linalg.norm(v, axis=1)
    fast = rows & (s > max_speed)
    if fast.any():
        scale = (max_speed + (s[fast] - max_speed) * np.exp(-dt / tau)) / s[fast]
        v[fast] *= scale[:, None]


def clamp_to_box(p: NDArray[np.float64], v: NDArray[np.float64], rows: NDArray[np.bool_],
                 lower: NDArray[np.float64], upper: NDArray[np.float64],
                 turn_back: float = 0.0) -> NDArray[np.float64] | None:
    """In place on ``p`` (K, 3) m and ``v`` (K, 3) m/s, world frame, for the rows ``rows`` (K,) bool:
    the position clipped into ``[lower, upper]`` (K, 3) m and, on a face it was clipped to, the velocity
    component pointing out of the box set to zero (``turn_back`` = 0), or, with ``turn_back = r`` in (0, 1],
    the mean of the mixture of "stopped at the wall" and "turned back" (module docstring).

    Returns the covariance spread (K, 3) ``[Δvar_p m², Δcov_pv m²/s, Δvar_v m²/s²]`` to add to each row's
    translational block (summed over the faces crossed; zero for the other rows), or None when no row crossed a
    face with its velocity pointing out (or ``r`` is 0)."""
    if not rows.any():
        return None
    below = rows[:, None] & (p < lower)
    above = rows[:, None] & (p > upper)
    if not (below.any() or above.any()):
        return None
    out_below, out_above = below & (v < 0.0), above & (v > 0.0)
    e = np.where(below, lower - p, 0.0) + np.where(above, p - upper, 0.0)  # overshoot beyond the face, m
    speed = np.abs(v)
    p[below] = lower[below]
    p[above] = upper[above]
    crossed = out_below | out_above
    r = float(turn_back)
    if r <= 0.0 or not crossed.any():
        v[crossed] = 0.0
        return None
    p[out_below] += r * e[out_below]
    p[out_above] -= r * e[out_above]
    v[crossed] *= -r
    w = r * (1.0 - r) * crossed
    return np.stack([(w * e * e).sum(1), (w * e * speed).sum(1), (w * speed * speed).sum(1)], axis=1)
