"""Compiled per-env loops of :class:`~karl.task.env.BatchedEnv`'s step: grasp and closure errors.

At a few hundred envs a numpy expression on (N, 4, 4) arrays costs a few microseconds of call
overhead whatever N is, and one control step used to chain hundreds of them.  These loops do
the same arithmetic per env in one call each; the numpy definitions they replace are spelled
out in the docstrings, and ``tests/test_kernels.py`` checks them against numpy.

Frames (all world frame, metres): ``T_world_tool0 = T_world_base · FK(q)`` (base translated by
``base_pos``, no rotation); ``T_world_tcp = T_world_tool0 · T_tool0_tcp``;
``T_world_cam = T_world_tool0 · T_tool0_cam`` (OpenCV axes); gripper keypoints
``P_g = T_world_tool0 · kp_tool0`` (N, 4, 3).
"""

from __future__ import annotations

import math

import numpy as np

from karl.geometry.jit import njit, njit_helper

#: Object symmetry codes for :func:`grasp_errors` (``ObjectSpec.symmetric``).
SYMMETRY_CODES = {"none": 0, "z": 1, "full": 2}

@njit
def grasp_errors(T_world_obj, T_obj_target, kp_tcp, P_g, T_world_tcp):
    """Target keypoints and the controller's errors to them.

    ``P_o = (T_world_obj · T_obj_target) · kp_tcp`` (N, K, 3): the gripper keypoints placed at the
    target grasp; ``dist = mean_k |P_g − P_o|`` (N,) m; ``rot_err`` (N,) rad = angle between the
    TCP and target orientations, ``arccos((tr(R_graspᵀ R_tcp) − 1) / 2)``.
    """
    n, nk = T_world_obj.shape[0], kp_tcp.shape[0]
    P_o = np.empty((n, nk, 3))
    dist = np.empty(n)
    rot = np.empty(n)
    G = np.empty((3, 4))
    for e in range(n):
        _compose34(T_world_obj[e], T_obj_target[e], G)
        d = 0.0
        for m in range(nk):
            s = 0.0
            for i in range(3):
                x = G[i, 0] * kp_tcp[m, 0] + G[i, 1] * kp_tcp[m, 1] + G[i, 2] * kp_tcp[m, 2] + G[i, 3]
                P_o[e, m, i] = x
                s += (P_g[e, m, i] - x) ** 2
            d += math.sqrt(s)
        dist[e] = d / nk
        tr = 0.0
        for i in range(3):
            for j in range(3):
                tr += G[i, j] * T_world_tcp[e, i, j]
        rot[e] = math.acos(min(max((tr - 1.0) / 2.0, -1.0), 1.0))
    return P_o, dist, rot


def closure_errors(T_world_obj, T_world_obj_est, T_obj_target, kp_tcp, P_g, symmetry) -> np.ndarray:
    """Largest gripper-keypoint distance (N,) m to the target grasp on the *true* object.

    The true pose is first re-expressed by the object's symmetry to be closest to the estimate
    (``symmetry`` 1: rotation about the object z axis by ``φ = atan2(M₁₀ − M₀₁, M₀₀ + M₁₁)`` with
    ``M = R_trueᵀ R_est``; 2: the estimate's orientation; 0: as is), because a grasp planned on
    any of those orientations is the same grasp on the real object.  ``symmetry`` is one code
    (:data:`SYMMETRY_CODES`) for all envs or one per env (N,) (a batch over several objects).
    """
    n = len(T_world_obj)
    sym = np.ascontiguousarray(np.broadcast_to(np.asarray(symmetry, np.int64), (n,)))
    return _closure_errors_kernel(T_world_obj, T_world_obj_est, T_obj_target, kp_tcp, P_g, sym)


@njit
def _closure_errors_kernel(T_world_obj, T_world_obj_est, T_obj_target, kp_tcp, P_g, symmetry):
    """:func:`closure_errors` with one symmetry code per env, ``symmetry`` (N,) int64."""
    n, nk = T_world_obj.shape[0], kp_tcp.shape[0]
    out = np.empty(n)
    T = np.zeros((4, 4))
    Rz = np.zeros((3, 3))
    G = np.empty((3, 4))
    for e in range(n):
        Tt, Te = T_world_obj[e], T_world_obj_est[e]
        for i in range(4):
            for j in range(4):
                T[i, j] = Tt[i, j]
        if symmetry[e] == 2:
            for i in range(3):
                for j in range(3):
                    T[i, j] = Te[i, j]
        elif symmetry[e] == 1:
            m00 = m01 = m10 = m11 = 0.0
            for k in range(3):
                m00 += Tt[k, 0] * Te[k, 0]
                m01 += Tt[k, 0] * Te[k, 1]
                m10 += Tt[k, 1] * Te[k, 0]
                m11 += Tt[k, 1] * Te[k, 1]
            phi = math.atan2(m10 - m01, m00 + m11)
            c, s = math.cos(phi), math.sin(phi)
            Rz[0, 0], Rz[0, 1], Rz[1, 0], Rz[1, 1], Rz[2, 2] = c, -s, s, c, 1.0
            for i in range(3):
                for j in range(3):
                    T[i, j] = Tt[i, 0] * Rz[0, j] + Tt[i, 1] * Rz[1, j] + Tt[i, 2] * Rz[2, j]
        _compose34(T, T_obj_target[e], G)
        worst = 0.0
        for m in range(nk):
            s2 = 0.0
            for i in range(3):
                x = G[i, 0] * kp_tcp[m, 0] + G[i, 1] * kp_tcp[m, 1] + G[i, 2] * kp_tcp[m, 2] + G[i, 3]
                s2 += (P_g[e, m, i] - x) ** 2
            worst = max(worst, math.sqrt(s2))
        out[e] = worst
    return out


@njit_helper
def _compose34(A, B, out):
    """Top three rows of the rigid product ``A · B`` (4×4 each) into ``out`` (3, 4)."""
    for i in range(3):
        for j in range(4):
            t = A[i, 3] if j == 3 else 0.0
            for k in range(3):
                t += A[i, k] * B[k, j]
            out[i, j] = t
