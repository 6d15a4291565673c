"""Batched arm frames of the eye-on-hand rig from joint angles (one compiled loop).

Frames (all world frame, metres): ``T_world_tool0 = T_world_base · FK(q)`` (base translated by
``base_pos``, no rotation); ``T_world_tcp = T_world_tool0 · T_tool0_tcp``;
``T_world_cam = T_world_tool0 · T_tool0_cam`` (OpenCV axes); gripper keypoints
``P_g = T_world_tool0 · kp_tool0`` (N, 4, 3).
"""

from __future__ import annotations

import numpy as np

from karl.geometry.jit import njit
from karl.sim.kinematics import dh_fk


def arm_frames(q, base_pos, T_tool0_tcp, T_tool0_cam, kp_tool0):
    """``(T_world_tool0, T_world_tcp, T_world_cam, P_g)`` for joint angles ``q`` (N, 6) rad."""
    return _frames(dh_fk(q), base_pos, T_tool0_tcp, T_tool0_cam, kp_tool0)


@njit
def _frames(T, base_pos, T_tool0_tcp, T_tool0_cam, kp_tool0):
    # T: fresh flange poses in the base frame, moved to the world frame in place
    n, nk = T.shape[0], kp_tool0.shape[0]
    tcp = np.zeros((n, 4, 4))
    cam = np.zeros((n, 4, 4))
    P_g = np.empty((n, nk, 3))
    for e in range(n):
        for i in range(3):
            T[e, i, 3] += base_pos[i]
        for i in range(3):
            for j in range(4):
                a = T[e, i, 3] if j == 3 else 0.0
                b = a
                for k in range(3):
                    a += T[e, i, k] * T_tool0_tcp[k, j]
                    b += T[e, i, k] * T_tool0_cam[k, j]
                tcp[e, i, j] = a
                cam[e, i, j] = b
            for m in range(nk):
                P_g[e, m, i] = (T[e, i, 0] * kp_tool0[m, 0] + T[e, i, 1] * kp_tool0[m, 1]
                                + T[e, i, 2] * kp_tool0[m, 2] + T[e, i, 3])
        tcp[e, 3, 3] = 1.0
        cam[e, 3, 3] = 1.0
    return T, tcp, cam, P_g
