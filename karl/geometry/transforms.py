"""Homogeneous transforms ``T_a_b`` (4x4, metres) and point transforms."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from karl.geometry.rotations import mat_to_quat, quat_to_mat

FloatArray = NDArray[np.floating]


def make_T(p: ArrayLike, q_or_R: ArrayLike) -> FloatArray:
    """Pose from a position ``(..., 3)`` and a quaternion ``(..., 4)`` or matrix ``(..., 3, 3)``."""
    p = np.asarray(p, dtype=float)
    rot = np.asarray(q_or_R, dtype=float)
    R = quat_to_mat(rot) if rot.shape[-1] == 4 else rot
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = p
    T[..., 3, 3] = 1.0
    return T


def T_to_pq(T: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Split a pose into position ``(..., 3)`` and quaternion ``(..., 4)``."""
    T = np.asarray(T, dtype=float)
    return T[..., :3, 3].copy(), mat_to_quat(T[..., :3, :3])


def invert(T_a_b: ArrayLike) -> FloatArray:
    """``T_b_a`` from ``T_a_b`` using the rigid-body structure (no general inverse)."""
    T = np.asarray(T_a_b, dtype=float)
    R = T[..., :3, :3]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ T[..., :3, 3, None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def compose(*Ts: ArrayLike) -> FloatArray:
    """``T_0 @ T_1 @ ...`` with broadcasting over batch dimensions."""
    out = np.asarray(Ts[0], dtype=float)
    for T in Ts[1:]:
        out = out @ np.asarray(T, dtype=float)
    return out


def transform_points(T_a_b: ArrayLike, p_b: ArrayLike) -> FloatArray:
    """Map point sets from frame *b* to frame *a*: ``p_a = R p_b + t``.

    ``T_a_b`` ``(..., 4, 4)``; ``p_b`` ``(..., K, 3)`` point sets (batch dimensions broadcast,
    so one ``(K, 3)`` set can be mapped by ``(N, 4, 4)`` poses) or a single point ``(3,)``.
    For one point per pose, use :func:`transform_point`.
    """
    T = np.asarray(T_a_b, dtype=float)
    p = np.asarray(p_b, dtype=float)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    if p.ndim == 1:
        return R @ p + t
    # p R^T + t: batched matmul is several times faster than einsum for these small shapes
    return p @ np.swapaxes(R, -1, -2) + t[..., None, :]


def transform_point(T_a_b: ArrayLike, p_b: ArrayLike) -> FloatArray:
    """One point per pose: ``T_a_b`` ``(..., 4, 4)``, ``p_b`` ``(..., 3)`` → ``(..., 3)``."""
    T = np.asarray(T_a_b, dtype=float)
    p = np.asarray(p_b, dtype=float)
    return (T[..., :3, :3] @ p[..., None])[..., 0] + T[..., :3, 3]
