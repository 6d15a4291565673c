"""Batched rotation maths on unit quaternions ``(w, x, y, z)`` and rotation vectors.

All functions are vectorised over leading dimensions and use float64 unless the
input is float32.  Angles are radians.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.floating]

#: Below this rotation angle (rad) the exponential/log maps use Taylor expansions.
_SMALL_ANGLE = 1e-8


def quat_normalize(q: ArrayLike) -> FloatArray:
    """Return ``q / |q|`` with the sign chosen so that ``w >= 0``.  Shape ``(..., 4)``."""
    q = np.asarray(q, dtype=float)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    q = q / n
    return np.where(q[..., :1] < 0.0, -q, q)


def quat_conj(q: ArrayLike) -> FloatArray:
    """Conjugate (= inverse for unit quaternions).  Shape ``(..., 4)``."""
    q = np.asarray(q, dtype=float)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_mul(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Hamilton product ``a ⊗ b`` (rotation ``b`` first, then ``a``).  Shape ``(..., 4)``."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_to_mat(q: ArrayLike) -> FloatArray:
    """Rotation matrix of unit quaternion ``q``.  ``(..., 4) -> (..., 3, 3)``."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = np.moveaxis(q, -1, 0)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    m = np.stack(
        [
            1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
            2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
            2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
        ],
        axis=-1,
    )
    return m.reshape(q.shape[:-1] + (3, 3))


def mat_to_quat(R: ArrayLike) -> FloatArray:
    """Unit quaternion (``w >= 0``) of rotation matrix ``R``.  ``(..., 3, 3) -> (..., 4)``.

    Uses the numerically stable branch on the largest of ``(w, x, y, z)``.
    """
    R = np.asarray(R, dtype=float)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    cand = np.stack([1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    k = np.argmax(cand, axis=-1)
    s = np.sqrt(np.maximum(np.take_along_axis(cand, k[..., None], -1)[..., 0], 1e-300)) * 2.0
    q = np.empty(R.shape[:-2] + (4,))
    r21, r12 = R[..., 2, 1], R[..., 1, 2]
    r02, r20 = R[..., 0, 2], R[..., 2, 0]
    r10, r01 = R[..., 1, 0], R[..., 0, 1]
    opts = [
        np.stack([0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s], -1),
        np.stack([(r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s], -1),
        np.stack([(r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s], -1),
        np.stack([(r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s], -1),
    ]
    for i, o in enumerate(opts):
        sel = k == i
        q[sel] = o[sel]
    return quat_normalize(q)


def rotvec_to_quat(v: ArrayLike) -> FloatArray:
    """Exponential map: rotation vector (rad) to unit quaternion.  ``(..., 3) -> (..., 4)``."""
    v = np.asarray(v, dtype=float)
    theta = np.linalg.norm(v, axis=-1, keepdims=True)
    half = 0.5 * theta
    small = theta < _SMALL_ANGLE
    # sin(theta/2)/theta -> 1/2 - theta^2/48 for small theta
    k = np.where(small, 0.5 - theta**2 / 48.0, np.sin(half) / np.where(small, 1.0, theta))
    return np.concatenate([np.cos(half), k * v], axis=-1)


def quat_to_rotvec(q: ArrayLike) -> FloatArray:
    """Logarithm map: unit quaternion to rotation vector with angle in ``[0, π]``.

    ``q`` and ``-q`` give the same result (the shorter rotation).  ``(..., 4) -> (..., 3)``.
    """
    q = np.asarray(q, dtype=float)
    q = np.where(q[..., :1] < 0.0, -q, q)
    w = np.clip(q[..., :1], -1.0, 1.0)
    xyz = q[..., 1:]
    s = np.linalg.norm(xyz, axis=-1, keepdims=True)
    theta = 2.0 * np.arctan2(s, w)
    small = s < _SMALL_ANGLE
    k = np.where(small, 2.0 / np.where(w == 0, 1.0, w), theta / np.where(small, 1.0, s))
    return k * xyz


def quat_apply(q: ArrayLike, p: ArrayLike) -> FloatArray:
    """Rotate points ``p`` (..., 3) by quaternions ``q`` (..., 4)."""
    q = np.asarray(q, dtype=float)
    p = np.asarray(p, dtype=float)
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * np.cross(u, p)
    return p + w * t + np.cross(u, t)


def rotation_angle_between(qa: ArrayLike, qb: ArrayLike) -> FloatArray:
    """Geodesic angle (rad, in ``[0, π]``) between two orientations.  ``(..., 4) -> (...)``."""
    d = np.abs(np.sum(np.asarray(qa, float) * np.asarray(qb, float), axis=-1))
    return 2.0 * np.arccos(np.clip(d, 0.0, 1.0))


def rpy_to_quat(rpy: ArrayLike) -> FloatArray:
    """Roll-pitch-yaw (URDF convention, fixed axes x then y then z, rad) to quaternion.

    Only for human-facing inputs (URDF origins, sampling ranges); never as state.
    """
    rpy = np.asarray(rpy, dtype=float)
    r, p, y = np.moveaxis(rpy, -1, 0)
    zeros = np.zeros_like(r)
    qx = rotvec_to_quat(np.stack([r, zeros, zeros], -1))
    qy = rotvec_to_quat(np.stack([zeros, p, zeros], -1))
    qz = rotvec_to_quat(np.stack([zeros, zeros, y], -1))
    return quat_mul(qz, quat_mul(qy, qx))


def random_quat(rng: np.random.Generator, size: int | tuple[int, ...] = ()) -> FloatArray:
    """Uniformly distributed unit quaternions (Shoemake's method)."""
    shape = (size,) if isinstance(size, int) else tuple(size)
    u1, u2, u3 = rng.random((3,) + shape)
    a, b = np.sqrt(1 - u1), np.sqrt(u1)
    q = np.stack(
        [a * np.sin(2 * np.pi * u2), a * np.cos(2 * np.pi * u2), b * np.sin(2 * np.pi * u3), b * np.cos(2 * np.pi * u3)],
        -1,
    )
    return quat_normalize(q)
