"""Batched UR5e forward kinematics from the published DH parameters, and a small IK.

The simulator's hot path needs the flange pose of N arms per step; evaluating the DH
chain in numpy for all envs at once is far cheaper than reading N ``MjData`` back.  The
MuJoCo model built from the URDF and this DH chain agree to well below 1 mm (tested).

Frames: ``base`` = the robot's REP-103 base frame (x forward, z up), placed at
``robot.toml:arm.base_pos`` in the world; ``tool0`` = UR flange frame (z out of the flange).
The UR controller's internal DH base frame is the REP-103 frame rotated by π about z.
"""

from __future__ import annotations

import math

import numpy as np

from karl.geometry.jit import njit

#: UR5e standard DH parameters (m, rad), Universal Robots' published values.
UR5E_DH_D = np.array([0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996])
UR5E_DH_A = np.array([0.0, -0.425, -0.3922, 0.0, 0.0, 0.0])
UR5E_DH_ALPHA = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])

_DH_CA, _DH_SA = np.cos(UR5E_DH_ALPHA), np.sin(UR5E_DH_ALPHA)

#: REP-103 base frame ← UR internal DH base frame (rotation by π about z).
T_BASE_DHBASE = np.diag([-1.0, -1.0, 1.0, 1.0])


def dh_fk(q: np.ndarray) -> np.ndarray:
    """Flange poses ``T_base_tool0`` (N, 4, 4) for joint angles ``q`` (N, 6) in rad.

    ``T = T_base_dhbase · A_1 ⋯ A_6`` with ``A_i = Rz(θ_i) Tz(d_i) Tx(a_i) Rx(α_i)``, evaluated per
    arm in a compiled loop (:func:`_dh_chain`).
    """
    q = np.ascontiguousarray(np.atleast_2d(np.asarray(q, dtype=float)))
    if q.ndim != 2 or q.shape[1] != 6:
        raise ValueError(f"q must have shape (N, 6), got {q.shape}")
    return _dh_chain(q, UR5E_DH_D, UR5E_DH_A, _DH_CA, _DH_SA)


@njit
def _dh_chain(q, d, a, ca, sa):
    n = q.shape[0]
    out = np.zeros((n, 4, 4))
    T = np.empty((3, 4))
    for e in range(n):
        # T_base_dhbase = diag(-1, -1, 1, 1)
        for i in range(3):
            for j in range(4):
                T[i, j] = 0.0
        T[0, 0], T[1, 1], T[2, 2] = -1.0, -1.0, 1.0
        for k in range(6):
            ct, st = math.cos(q[e, k]), math.sin(q[e, k])
            # A = [[ct, -st ca, st sa, a ct], [st, ct ca, -ct sa, a st], [0, sa, ca, d], [0, 0, 0, 1]]
            for i in range(3):
                t0, t1, t2 = T[i, 0], T[i, 1], T[i, 2]
                T[i, 0] = t0 * ct + t1 * st
                T[i, 1] = -t0 * st * ca[k] + t1 * ct * ca[k] + t2 * sa[k]
                T[i, 2] = t0 * st * sa[k] - t1 * ct * sa[k] + t2 * ca[k]
                T[i, 3] = T[i, 3] + t0 * a[k] * ct + t1 * a[k] * st + t2 * d[k]
        for i in range(3):
            for j in range(4):
                out[e, i, j] = T[i, j]
        out[e, 3, 3] = 1.0
    return out


def _pose_error(T: np.ndarray, T_goal: np.ndarray) -> np.ndarray:
    dp = T_goal[:3, 3] - T[:3, 3]
    Rerr = T_goal[:3, :3] @ T[:3, :3].T
    w = 0.5 * np.array([Rerr[2, 1] - Rerr[1, 2], Rerr[0, 2] - Rerr[2, 0], Rerr[1, 0] - Rerr[0, 1]])
    return np.concatenate([dp, w])


def solve_ik(
    T_base_tool0_goal: np.ndarray,
    q0: np.ndarray,
    *,
    iters: int = 200,
    damping: float = 1e-3,
    tol: float = 1e-6,
) -> tuple[np.ndarray, float]:
    """Damped-least-squares IK for one flange pose.  Returns (q (6,), residual norm)."""
    q = np.asarray(q0, dtype=float).copy()
    eps = 1e-6
    err = np.inf
    for _ in range(iters):
        T = dh_fk(q[None])[0]
        e = _pose_error(T, T_base_tool0_goal)
        err = float(np.linalg.norm(e))
        if err < tol:
            break
        Q = q[None] + eps * np.eye(6)
        Ts = dh_fk(Q)
        J = np.stack([(_pose_error(T, Ts[k]) * -1 + 0) * -1 / eps for k in range(6)], axis=1)
        dq = J.T @ np.linalg.solve(J @ J.T + damping * np.eye(6), e)
        q += dq
    return q, err


def tcp_jacobian(q: np.ndarray, T_tool0_tcp: np.ndarray, eps: float = 1e-5) -> np.ndarray:
    """Geometric TCP Jacobians (N, 6, 6) at joint angles ``q`` (N, 6) rad, base frame.

    Rows 0–2 map joint speeds (rad/s) to the TCP's linear velocity (m/s), rows 3–5 to its angular
    velocity (rad/s), both in the base frame; ``T_tool0_tcp`` (4, 4) places the TCP on the flange.
    Forward differences of :func:`dh_fk` with step ``eps`` rad (the rotation part from the skew part of
    ``ΔR Rᵀ``)."""
    q = np.atleast_2d(np.asarray(q, float))
    n = q.shape[0]
    Q = np.repeat(q[:, None, :], 7, axis=1)
    Q[:, 1:, :] += eps * np.eye(6)[None]
    T = dh_fk(Q.reshape(-1, 6)).reshape(n, 7, 4, 4) @ T_tool0_tcp
    J = np.empty((n, 6, 6))
    J[:, :3, :] = np.swapaxes((T[:, 1:, :3, 3] - T[:, :1, :3, 3]) / eps, 1, 2)
    dR = T[:, 1:, :3, :3] @ np.swapaxes(T[:, :1, :3, :3], 2, 3)
    J[:, 3:, :] = np.swapaxes(
        0.5 * np.stack([dR[..., 2, 1] - dR[..., 1, 2], dR[..., 0, 2] - dR[..., 2, 0], dR[..., 1, 0] - dR[..., 0, 1]], -1)
        / eps, 1, 2,
    )
    return J


def dls_joint_velocities(J: np.ndarray, twist: np.ndarray, damping: float = 1e-3) -> np.ndarray:
    """Joint speeds (N, 6) rad/s that realise TCP twists (N, 6) ``[v; ω]`` (m/s, rad/s) through Jacobians
    ``J`` (N, 6, 6): damped least squares ``q̇ = Jᵀ (J Jᵀ + λ I)⁻¹ [v; ω]`` with ``λ = damping``."""
    JJt = J @ np.swapaxes(J, 1, 2) + damping * np.eye(6)
    return np.einsum("nji,nj->ni", J, np.linalg.solve(JJt, np.asarray(twist, float)[..., None])[..., 0])
