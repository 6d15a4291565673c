"""Compiled (numba) per-element rotation helpers for the simulator's fused kernels.

The vectorised numpy functions of :mod:`karl.geometry.rotations` are the reference: these
scalar versions follow the same conventions (unit quaternions ``(w, x, y, z)``, Hamilton
product, rotation vectors in rad, ``w >= 0`` after normalisation) and the same small-angle
series, so a kernel built from them agrees with the numpy path to rounding
(``tests/test_kernels.py``).  They are meant to be called from other ``@njit`` functions on
one element at a time, writing into caller-provided output slices (no allocation).

``njit`` here is numba's with ``cache=True`` (compiled once per machine into
``__pycache__``) and ``error_model="numpy"`` (division by zero gives inf/NaN as in numpy,
instead of raising).
"""

from __future__ import annotations

import math

import numba
import numpy as np

#: Compile once, cache on disk, numpy's floating-point error semantics.
njit = numba.njit(cache=True, error_model="numpy", nogil=True)
#: For the per-element helpers below: inlined into the calling kernel (numba IR inlining), so
#: passing array rows to them costs no call and no reference counting inside hot loops.
njit_helper = numba.njit(cache=True, error_model="numpy", nogil=True, inline="always")

#: Same threshold as :data:`karl.geometry.rotations._SMALL_ANGLE` (rad).
SMALL_ANGLE = 1e-8


@njit_helper
def quat_mul_into(a, b, out):
    """``out = a ⊗ b`` for (4,) quaternions (``out`` must not alias ``a`` or ``b``)."""
    aw, ax, ay, az = a[0], a[1], a[2], a[3]
    bw, bx, by, bz = b[0], b[1], b[2], b[3]
    out[0] = aw * bw - ax * bx - ay * by - az * bz
    out[1] = aw * bx + ax * bw + ay * bz - az * by
    out[2] = aw * by - ax * bz + ay * bw + az * bx
    out[3] = aw * bz + ax * by - ay * bx + az * bw


@njit_helper
def quat_normalize_inplace(q):
    """``q ← q / |q|`` (sign kept)."""
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    for i in range(4):
        q[i] /= n


@njit_helper
def rotvec_to_quat_into(vx, vy, vz, out):
    """Exponential map of the rotation vector ``(vx, vy, vz)`` (rad) into ``out`` (4,)."""
    theta = math.sqrt(vx * vx + vy * vy + vz * vz)
    half = 0.5 * theta
    if theta < SMALL_ANGLE:
        k = 0.5 - theta * theta / 48.0
    else:
        k = math.sin(half) / theta
    out[0] = math.cos(half)
    out[1] = k * vx
    out[2] = k * vy
    out[3] = k * vz


@njit_helper
def quat_to_rotvec_into(q, out):
    """Logarithm map of unit quaternion ``q`` (4,) into ``out`` (3,), angle in [0, π]."""
    sgn = -1.0 if q[0] < 0.0 else 1.0
    w = min(max(sgn * q[0], -1.0), 1.0)
    x, y, z = sgn * q[1], sgn * q[2], sgn * q[3]
    s = math.sqrt(x * x + y * y + z * z)
    if s < SMALL_ANGLE:
        k = 2.0 / (1.0 if w == 0.0 else w)
    else:
        k = 2.0 * math.atan2(s, w) / s
    out[0] = k * x
    out[1] = k * y
    out[2] = k * z


@njit_helper
def quat_to_mat_into(q, R):
    """Rotation matrix of unit quaternion ``q`` (4,) into ``R`` (3, 3) (any 3×3 slice)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    R[0, 0] = 1 - 2 * (yy + zz)
    R[0, 1] = 2 * (xy - wz)
    R[0, 2] = 2 * (xz + wy)
    R[1, 0] = 2 * (xy + wz)
    R[1, 1] = 1 - 2 * (xx + zz)
    R[1, 2] = 2 * (yz - wx)
    R[2, 0] = 2 * (xz - wy)
    R[2, 1] = 2 * (yz + wx)
    R[2, 2] = 1 - 2 * (xx + yy)


@njit_helper
def mat_to_quat_into(R, out):
    """Unit quaternion (``w >= 0``) of rotation matrix ``R`` (3, 3) into ``out`` (4,).

    Branches on the largest of ``(w, x, y, z)`` as :func:`karl.geometry.rotations.mat_to_quat`.
    """
    m00, m11, m22 = R[0, 0], R[1, 1], R[2, 2]
    tr = m00 + m11 + m22
    c0, c1, c2, c3 = 1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22
    k, best = 0, c0
    if c1 > best:
        k, best = 1, c1
    if c2 > best:
        k, best = 2, c2
    if c3 > best:
        k, best = 3, c3
    s = math.sqrt(max(best, 1e-300)) * 2.0
    r21, r12, r02, r20, r10, r01 = R[2, 1], R[1, 2], R[0, 2], R[2, 0], R[1, 0], R[0, 1]
    if k == 0:
        out[0], out[1], out[2], out[3] = 0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s
    elif k == 1:
        out[0], out[1], out[2], out[3] = (r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s
    elif k == 2:
        out[0], out[1], out[2], out[3] = (r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s
    else:
        out[0], out[1], out[2], out[3] = (r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s
    quat_normalize_inplace(out)
    if out[0] < 0.0:
        for i in range(4):
            out[i] = -out[i]


@njit
def make_T_batch(p, q):
    """Poses (N, 4, 4) from positions ``p`` (N, 3) m and unit quaternions ``q`` (N, 4)."""
    n = p.shape[0]
    T = np.zeros((n, 4, 4))
    for i in range(n):
        quat_to_mat_into(q[i], T[i])
        T[i, 0, 3], T[i, 1, 3], T[i, 2, 3] = p[i, 0], p[i, 1], p[i, 2]
        T[i, 3, 3] = 1.0
    return T


@njit
def mat_to_quat_batch(T):
    """Quaternions (N, 4) of the rotation blocks of ``T`` (N, ≥3, ≥3) (poses or matrices)."""
    n = T.shape[0]
    out = np.empty((n, 4))
    for i in range(n):
        mat_to_quat_into(T[i], out[i])
    return out
