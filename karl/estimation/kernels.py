"""Compiled row loops of :class:`~karl.estimation.batched.BatchedPoseEKF`'s predict and update.

Each function runs one filter row (one env, or one IMM model of one env) at a time over the
structured covariance of the batched filter: the translational block ``C ⊗ I₃`` as three
numbers ``C = [var_p, cov_pv, var_v]`` and the rotational 6×6 block ``Pa`` over ``[δθ, δω]``.
The equations are the ones written out in :mod:`karl.estimation.batched`; these loops replace
its chains of small (N, 6, 6) numpy products, whose per-call overhead dominated the
simulator's step at a few hundred envs.  Gating decisions, IMM mixing and bookkeeping stay
in numpy.  Outputs are new arrays (the filter's state arrays are never written in place).

Shapes: K rows; ``p``, ``v``, ``w`` (K, 3); ``q`` (K, 4) wxyz; ``C`` (K, 3); ``Pa`` (K, 6, 6).
"""

from __future__ import annotations

import math

import numpy as np

from karl.geometry.jit import (
    njit,
    quat_mul_into,
    quat_normalize_inplace,
    quat_to_mat_into,
    quat_to_rotvec_into,
    rotvec_to_quat_into,
)

#: Series threshold of the SO(3) coefficients, as :data:`karl.estimation.model.SMALL_ANGLE` (rad).
_SO3_SMALL = 1e-4


@njit
def predict_rows(p, q, v, w, C, Pa, dt, q_unit_lin, accel_density, ang_accel_density, Q_unit):
    """Constant-velocity prediction by ``dt`` s of every row.

    ``p ← p + v dt``, ``q ← exp(w dt) ⊗ q``; ``C ← F C Fᵀ + q_a [dt³/3, dt²/2, dt]`` with
    ``F = [[1, dt], [0, 1]]``; ``Pa ← F Pa Fᵀ + q_α Q_unit`` with
    ``F = [[R(w dt), dt J_l(w dt)], [0, I]]``, symmetrised.  ``q_unit_lin`` (3,) and ``Q_unit``
    (6, 6) are the unit-density process noise terms; densities are per row (K,).
    Returns new ``(p, q, C, Pa)``.
    """
    n = p.shape[0]
    p2 = np.empty_like(p)
    q2 = np.empty_like(q)
    C2 = np.empty_like(C)
    Pa2 = np.empty_like(Pa)
    dq = np.empty(4)
    F = np.zeros((3, 3))
    J = np.zeros((3, 3))
    FP = np.empty((6, 6))
    for i in range(n):
        phx, phy, phz = w[i, 0] * dt, w[i, 1] * dt, w[i, 2] * dt
        rotvec_to_quat_into(phx, phy, phz, dq)
        quat_mul_into(dq, q[i], q2[i])
        quat_normalize_inplace(q2[i])
        for k in range(3):
            p2[i, k] = p[i, k] + v[i, k] * dt
        a, b, d = C[i, 0], C[i, 1], C[i, 2]
        qa = accel_density[i]
        C2[i, 0] = a + 2.0 * dt * b + dt * dt * d + qa * q_unit_lin[0]
        C2[i, 1] = b + dt * d + qa * q_unit_lin[1]
        C2[i, 2] = d + qa * q_unit_lin[2]
        # R(φ) and J_l(φ) = I + B K + C K² (K = [φ]×)
        quat_to_mat_into(dq, F)
        t2 = phx * phx + phy * phy + phz * phz
        th = math.sqrt(t2)
        if th < _SO3_SMALL:
            Bc = 0.5 - t2 / 24.0
            Cc = 1.0 / 6.0 - t2 / 120.0
        else:
            Bc = (1.0 - math.cos(th)) / (th * th)
            Cc = (th - math.sin(th)) / (th * th * th)
        dg = 1.0 - Cc * t2
        J[0, 0], J[0, 1], J[0, 2] = dg + Cc * phx * phx, -Bc * phz + Cc * phx * phy, Bc * phy + Cc * phx * phz
        J[1, 0], J[1, 1], J[1, 2] = Bc * phz + Cc * phy * phx, dg + Cc * phy * phy, -Bc * phx + Cc * phy * phz
        J[2, 0], J[2, 1], J[2, 2] = -Bc * phy + Cc * phz * phx, Bc * phx + Cc * phz * phy, dg + Cc * phz * phz
        P = Pa[i]
        # FP = F P with F = [[R, dt J], [0, I]]
        for r in range(3):
            for c in range(6):
                s = 0.0
                for k in range(3):
                    s += F[r, k] * P[k, c] + dt * J[r, k] * P[3 + k, c]
                FP[r, c] = s
                FP[3 + r, c] = P[3 + r, c]
        # (F P) Fᵀ + q_α Q_unit, symmetrised
        qw = ang_accel_density[i]
        out = Pa2[i]
        for r in range(6):
            for c in range(3):
                s = 0.0
                for k in range(3):
                    s += FP[r, k] * F[c, k] + dt * FP[r, 3 + k] * J[c, k]
                out[r, c] = s
                out[r, 3 + c] = FP[r, 3 + c]
        for r in range(6):
            for c in range(6):
                out[r, c] += qw * Q_unit[r, c]
        for r in range(6):
            for c in range(r + 1, 6):
                m = 0.5 * (out[r, c] + out[c, r])
                out[r, c] = m
                out[c, r] = m
    return p2, q2, C2, Pa2


@njit
def innovation_rows(p, q, C, Pa, zp, zq, use, rp, ra):
    """Innovations and their Mahalanobis terms per row.

    ``y_p = z_p − p`` (m), ``y_θ = log(z_q ⊗ q⁻¹)`` (rad), zero where ``use`` is False;
    ``s = var_p + r_p``; ``S = Pa[:3, :3] + r_θ I`` inverted by closed-form Cholesky (NaN when not
    positive definite).  Returns ``(y_p (K, 3), y_θ (K, 3), S⁻¹ (K, 3, 3), s (K,),
    d²_p = |y_p|²/s (K,), d²_θ = y_θᵀ S⁻¹ y_θ (K,), log det S (K,))``.
    """
    n = p.shape[0]
    yp = np.zeros((n, 3))
    ya = np.zeros((n, 3))
    Si = np.empty((n, 3, 3))
    s_out = np.empty(n)
    d2p = np.empty(n)
    d2r = np.empty(n)
    logdet = np.empty(n)
    qc = np.empty(4)
    dq = np.empty(4)
    for i in range(n):
        if use[i]:
            for k in range(3):
                yp[i, k] = zp[i, k] - p[i, k]
            qc[0], qc[1], qc[2], qc[3] = q[i, 0], -q[i, 1], -q[i, 2], -q[i, 3]
            quat_mul_into(zq[i], qc, dq)
            quat_to_rotvec_into(dq, ya[i])
        s = C[i, 0] + rp[i]
        s_out[i] = s
        d2p[i] = (yp[i, 0] ** 2 + yp[i, 1] ** 2 + yp[i, 2] ** 2) / s
        r = ra[i]
        s00, s10, s20 = Pa[i, 0, 0] + r, Pa[i, 1, 0], Pa[i, 2, 0]
        s11, s21, s22 = Pa[i, 1, 1] + r, Pa[i, 2, 1], Pa[i, 2, 2] + r
        l00 = math.sqrt(s00)
        m00 = 1.0 / l00
        l10 = s10 * m00
        l20 = s20 * m00
        l11 = math.sqrt(s11 - l10 * l10)
        m11 = 1.0 / l11
        l21 = (s21 - l20 * l10) * m11
        l22 = math.sqrt(s22 - l20 * l20 - l21 * l21)
        m22 = 1.0 / l22
        m10 = -l10 * m00 * m11
        m21 = -l21 * m11 * m22
        m20 = -(l20 * m00 + l21 * m10) * m22
        S = Si[i]
        S[0, 0] = m00 * m00 + m10 * m10 + m20 * m20
        S[0, 1] = S[1, 0] = m10 * m11 + m20 * m21
        S[0, 2] = S[2, 0] = m20 * m22
        S[1, 1] = m11 * m11 + m21 * m21
        S[1, 2] = S[2, 1] = m21 * m22
        S[2, 2] = m22 * m22
        logdet[i] = 2.0 * math.log(l00 * l11 * l22)
        acc = 0.0
        for r_ in range(3):
            t = 0.0
            for c in range(3):
                t += S[r_, c] * ya[i, c]
            acc += ya[i, r_] * t
        d2r[i] = acc
    return yp, ya, Si, s_out, d2p, d2r, logdet


@njit
def correct_rows(p, q, v, w, C, Pa, yp, ya, Si, s, passed, rp, ra):
    """Measurement correction of the rows where ``passed`` (others: unchanged, ``Pa`` symmetrised).

    Translation per axis: ``K = [var_p, cov_pv]/s``, ``δp = K₀ y_p``, ``δv = K₁ y_p``, Joseph form
    ``C⁺ = (I − K H) C (I − K H)ᵀ + K r Kᵀ``.  Rotation: ``K = Pa[:, :3] S⁻¹`` (6×3),
    ``[δθ, δω] = K y_θ``, ``M = Pa − K Pa[:3]``, ``Pa⁺ = M − (M[:, :3] − r K) Kᵀ`` (Joseph form for
    ``H = [I 0]``), then the reset ``q ← exp(δθ) ⊗ q`` with ``Pa_θ· ← G Pa_θ·``, ``Pa_·θ ← Pa_·θ Gᵀ``,
    ``G = I + ½[δθ]×``.  Returns new ``(p, q, v, w, C, Pa)``.
    """
    n = p.shape[0]
    p2, q2, v2, w2 = p.copy(), q.copy(), v.copy(), w.copy()
    C2 = C.copy()
    Pa2 = np.empty_like(Pa)
    K = np.empty((6, 3))
    Kt = np.empty((3, 6))
    Mj = np.empty((6, 6))
    dx = np.empty(6)
    G = np.empty((3, 3))
    tmp = np.empty((6, 6))
    dq = np.empty(4)
    for i in range(n):
        P = Pa[i]
        out = Pa2[i]
        if not passed[i]:
            for r in range(6):
                for c in range(6):
                    out[r, c] = 0.5 * (P[r, c] + P[c, r])
            continue
        a, b, d = C[i, 0], C[i, 1], C[i, 2]
        r_p = rp[i]
        k1, k2 = a / s[i], b / s[i]
        C2[i, 0] = (1.0 - k1) ** 2 * a + r_p * k1 * k1
        C2[i, 1] = (1.0 - k1) * (b - k2 * a) + r_p * k1 * k2
        C2[i, 2] = d - 2.0 * k2 * b + k2 * k2 * a + r_p * k2 * k2
        for k in range(3):
            p2[i, k] = p[i, k] + k1 * yp[i, k]
            v2[i, k] = v[i, k] + k2 * yp[i, k]
        S = Si[i]
        for r in range(6):
            for c in range(3):
                t = 0.0
                for k in range(3):
                    t += P[r, k] * S[k, c]
                K[r, c] = t
                Kt[c, r] = t  # S and P symmetric: Kᵀ = S⁻¹ P[:3]
        for r in range(6):
            t = 0.0
            for k in range(3):
                t += K[r, k] * ya[i, k]
            dx[r] = t
        for r in range(6):
            for c in range(6):
                t = P[r, c]
                for k in range(3):
                    t -= K[r, k] * P[k, c]
                Mj[r, c] = t
        r_a = ra[i]
        for r in range(6):
            for c in range(6):
                t = Mj[r, c]
                for k in range(3):
                    t -= (Mj[r, k] - r_a * K[r, k]) * Kt[k, c]
                tmp[r, c] = t
        hx, hy, hz = 0.5 * dx[0], 0.5 * dx[1], 0.5 * dx[2]
        G[0, 0], G[0, 1], G[0, 2] = 1.0, -hz, hy
        G[1, 0], G[1, 1], G[1, 2] = hz, 1.0, -hx
        G[2, 0], G[2, 1], G[2, 2] = -hy, hx, 1.0
        # rows 0..2 ← G · rows 0..2
        for c in range(6):
            t0 = G[0, 0] * tmp[0, c] + G[0, 1] * tmp[1, c] + G[0, 2] * tmp[2, c]
            t1 = G[1, 0] * tmp[0, c] + G[1, 1] * tmp[1, c] + G[1, 2] * tmp[2, c]
            t2 = G[2, 0] * tmp[0, c] + G[2, 1] * tmp[1, c] + G[2, 2] * tmp[2, c]
            tmp[0, c], tmp[1, c], tmp[2, c] = t0, t1, t2
        # columns 0..2 ← columns 0..2 · Gᵀ
        for r in range(6):
            t0 = tmp[r, 0] * G[0, 0] + tmp[r, 1] * G[0, 1] + tmp[r, 2] * G[0, 2]
            t1 = tmp[r, 0] * G[1, 0] + tmp[r, 1] * G[1, 1] + tmp[r, 2] * G[1, 2]
            t2 = tmp[r, 0] * G[2, 0] + tmp[r, 1] * G[2, 1] + tmp[r, 2] * G[2, 2]
            tmp[r, 0], tmp[r, 1], tmp[r, 2] = t0, t1, t2
        for r in range(6):
            for c in range(6):
                out[r, c] = 0.5 * (tmp[r, c] + tmp[c, r])
        rotvec_to_quat_into(dx[0], dx[1], dx[2], dq)
        quat_mul_into(dq, q[i], q2[i])
        quat_normalize_inplace(q2[i])
        for k in range(3):
            w2[i, k] = w[i, k] + dx[3 + k]
    return p2, q2, v2, w2, C2, Pa2
