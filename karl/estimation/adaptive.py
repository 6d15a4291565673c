"""Interacting multiple models (IMM) on the pose error state: the adaptive variant (beyond KARL).

KARL's EKF "update size cannot be tuned for different object speeds" (paper §V-D): one fixed Q
makes the filter either smooth and slow to follow a change of speed, or quick and noisy.  The IMM
runs two constant-velocity models on the same state — *smooth* (``[noise]`` densities) and
*manoeuvre* (``[adaptive]`` densities, much larger) — and lets the measurements weigh them.

One IMM cycle for mode probabilities ``μ`` (M,) and the Markov matrix ``Π`` (``Π[i, j]`` = P(model
i → j) per step, from mean sojourn times ``τ``: ``Π[j, j] = exp(−dt/τ_j)``)::

    mixing     c_j = Σ_i Π_ij μ_i,   μ_{i|j} = Π_ij μ_i / c_j
               δ_ij = x_i ⊟ x_j,     δ̄_j = Σ_i μ_{i|j} δ_ij
               x0_j = x_j ⊞ δ̄_j,     P0_j = Σ_i μ_{i|j} (P_i + (δ_ij − δ̄_j)(δ_ij − δ̄_j)ᵀ)
    predict    each model from (x0_j, P0_j) with its own Q_j;   μ ← c
    update     each model with the same pose;  log μ_j += log N(y_j; 0, S_j);  normalise
    output     δ_j = x_j ⊟ x_0,  δ̄ = Σ μ_j δ_j,  x̂ = x_0 ⊞ δ̄,  P̂ = Σ μ_j (P_j + (δ_j − δ̄)(δ_j − δ̄)ᵀ)

``⊟``/``⊞`` are the error-state difference and injection of :mod:`karl.estimation.model`
(``[p_a − p_b, log(q_a ⊗ q_b⁻¹), v_a − v_b, w_a − w_b]``).  The filters keep the covariance
block-diagonal over ``[δp, δv]`` and ``[δθ, δω]``, with an isotropic translational block
``C ⊗ I₃`` (exact for each model: P0, Q and R are isotropic, see :mod:`karl.estimation.batched`).
The spread terms ``(δ − δ̄)(δ − δ̄)ᵀ`` would break that structure, so they are moment-matched
within it: cross terms between the blocks are dropped and the translational spread is replaced by
its isotropic part ``tr/3`` per 2×2 entry (an approximation of the IMM on top of its usual
first-order treatment of the manifold).  A measurement is gated out only when
it fails the χ² gate under every model, so a genuine manoeuvre passes under the manoeuvre model
while the smooth model still rejects it.

Arrays: model axis first for states (``p`` (M, ..., 3), ``C_lin`` (M, ..., 3), ``P_ang``
(M, ..., 6, 6)), last for ``μ`` (..., M).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from karl.estimation.config import AdaptiveConfig, NoiseConfig
from karl.geometry import quat_conj, quat_mul, quat_to_rotvec, rotvec_to_quat

FloatArray = NDArray[np.float64]


def model_densities(noise: NoiseConfig, adaptive: AdaptiveConfig) -> tuple[FloatArray, FloatArray]:
    """Per-model (smooth, manoeuvre) linear (m²/s³) and angular (rad²/s³) acceleration densities."""
    return (
        np.array([noise.accel_density, adaptive.manoeuvre_accel_density]),
        np.array([noise.ang_accel_density, adaptive.manoeuvre_ang_accel_density]),
    )


def transition_matrix(dt: float, adaptive: AdaptiveConfig) -> FloatArray:
    """Markov matrix ``Π`` (2, 2) for a step of ``dt`` s: ``Π[j, j] = exp(−dt / τ_j)``."""
    a = math.exp(-dt / adaptive.smooth_sojourn_s)
    b = math.exp(-dt / adaptive.manoeuvre_sojourn_s)
    return np.array([[a, 1.0 - a], [1.0 - b, b]])


def initial_probs(adaptive: AdaptiveConfig) -> FloatArray:
    """Mode probabilities (2,) right after (re)initialisation."""
    return np.array([adaptive.initial_smooth_prob, 1.0 - adaptive.initial_smooth_prob])


def boxminus(p_a, q_a, v_a, w_a, p_b, q_b, v_b, w_b) -> tuple[FloatArray, FloatArray]:
    """Error-state difference ``x_a ⊟ x_b`` as its translational ``[δp, δv]`` and rotational
    ``[δθ, δω]`` halves, (..., 6) each."""
    lin = np.concatenate([p_a - p_b, v_a - v_b], -1)
    ang = np.concatenate([quat_to_rotvec(quat_mul(q_a, quat_conj(q_b))), w_a - w_b], -1)
    return lin, ang


def boxplus(p, q, v, w, d_lin, d_ang):
    """Injection ``x ⊞ δ``: ``(p + δp, exp(δθ) ⊗ q, v + δv, w + δω)`` with the quaternion renormalised."""
    qn = quat_mul(rotvec_to_quat(d_ang[..., 0:3]), q)
    qn = qn / np.linalg.norm(qn, axis=-1, keepdims=True)
    return p + d_lin[..., 0:3], qn, v + d_lin[..., 3:6], w + d_ang[..., 3:6]


def _outer(a: FloatArray) -> FloatArray:
    return a[..., :, None] * a[..., None, :]


def _sym(P: FloatArray) -> FloatArray:
    return 0.5 * (P + np.swapaxes(P, -1, -2))


def _iso_spread(d_lin: FloatArray) -> FloatArray:
    """Isotropic part ``(1/3) D Dᵀ`` (…, 3) = ``[|δp|², δp·δv, |δv|²] / 3`` of a translational spread."""
    dp, dv = d_lin[..., 0:3], d_lin[..., 3:6]
    return np.stack([(dp * dp).sum(-1), (dp * dv).sum(-1), (dv * dv).sum(-1)], -1) / 3.0


def imm_mix(mu: FloatArray, Pi: FloatArray, p, q, v, w, C_lin, P_ang):
    """Mixing step.

    States ``p`` (M, ..., 3) etc.; translational covariance ``C_lin`` (M, ..., 3) = per-axis
    ``[var_p, cov_pv, var_v]`` (the block is ``C ⊗ I₃``); rotational block ``P_ang`` (M, ..., 6, 6)
    over ``[δθ, δω]``.  Returns ``(p0, q0, v0, w0, C0_lin, P0_ang, c)`` with ``c`` (..., M).
    Spread terms: per block, the translational one projected on the isotropic form.
    """
    M = mu.shape[-1]
    c = mu @ Pi  # c_j = Σ_i μ_i Π_ij
    outs: list[list[FloatArray]] = [[] for _ in range(6)]
    for j in range(M):
        wts = [Pi[i, j] * mu[..., i] / c[..., j] for i in range(M)]  # μ_{i|j}
        d = [boxminus(p[i], q[i], v[i], w[i], p[j], q[j], v[j], w[j]) for i in range(M)]
        dl = sum(wt[..., None] * di[0] for wt, di in zip(wts, d))
        da = sum(wt[..., None] * di[1] for wt, di in zip(wts, d))
        pj, qj, vj, wj = boxplus(p[j], q[j], v[j], w[j], dl, da)
        Cl = sum(wt[..., None] * (C_lin[i] + _iso_spread(d[i][0] - dl)) for i, wt in enumerate(wts))
        Pa = sum(wt[..., None, None] * (P_ang[i] + _outer(d[i][1] - da)) for i, wt in enumerate(wts))
        for k, val in enumerate((pj, qj, vj, wj, Cl, _sym(Pa))):
            outs[k].append(val)
    return tuple(np.stack(o) for o in outs) + (c,)


def imm_combine(mu: FloatArray, p, q, v, w, C_lin, P_ang):
    """Moment-matched output ``(p, q, v, w, C_lin, P_ang)`` (model axis removed) around model 0's state."""
    M = mu.shape[-1]
    d = [boxminus(p[j], q[j], v[j], w[j], p[0], q[0], v[0], w[0]) for j in range(M)]
    dl = sum(mu[..., j, None] * d[j][0] for j in range(M))
    da = sum(mu[..., j, None] * d[j][1] for j in range(M))
    pc, qc, vc, wc = boxplus(p[0], q[0], v[0], w[0], dl, da)
    Cl = sum(mu[..., j, None] * (C_lin[j] + _iso_spread(d[j][0] - dl)) for j in range(M))
    Pa = sum(mu[..., j, None, None] * (P_ang[j] + _outer(d[j][1] - da)) for j in range(M))
    return pc, qc, vc, wc, Cl, _sym(Pa)


def update_mode_probs(mu: FloatArray, loglik: FloatArray, used: NDArray[np.bool_]) -> FloatArray:
    """``μ_j ∝ μ_j exp(loglik_j)`` where ``used`` (...,), unchanged elsewhere.  ``loglik`` (..., M)."""
    ll = np.where(np.isfinite(loglik), loglik, -np.inf)
    m = np.max(ll, axis=-1, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    w = mu * np.exp(ll - m)
    s = w.sum(-1, keepdims=True)
    new = np.where(s > 0.0, w / np.where(s > 0.0, s, 1.0), mu)
    return np.where(np.asarray(used, bool)[..., None], new, mu)
