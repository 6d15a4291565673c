"""A classical position-based visual servoing (PBVS) controller, as a baseline and demo.

Per env: twist ``[v; ω] = [k_p (p_pre − p_tcp) + v̂_obj; k_r log(R_grasp R_tcpᵀ)]`` (world frame,
m/s and rad/s, norm-limited), where ``p_pre`` lies on the grasp's approach axis, ``min(d − 2 cm,
8 cm)`` behind the grasp at distance ``d`` (so the gripper comes in along the approach and ends on
the grasp), and ``v̂_obj`` is the EKF's object velocity (feed-forward: without it a P-controller
trails a moving object by ``v / k_p``, 3 cm at 5 cm/s); joint speeds ``q̇ = Jᵀ (J Jᵀ + λ I)⁻¹ twist`` from the DH
Jacobian of the TCP, and a close command once the TCP is within ``close_dist`` m and
``close_angle`` rad of the target grasp.  It reads the same simulator state the policy's
observation is built from (the estimated object pose and the selected grasp).
"""

from __future__ import annotations

import numpy as np

from karl.geometry import mat_to_quat, quat_to_rotvec
from karl.task.env import BatchedEnv
from karl.sim.kinematics import dh_fk


class PBVSController:
    def __init__(
        self,
        k_p: float = 1.5,
        k_r: float = 1.5,
        v_max: float = 0.25,
        w_max: float = 1.0,
        damping: float = 1e-3,
        close_dist: float = 0.012,
        close_angle: float = 0.15,
        standoff: float = 0.0,
        feed_forward: bool = True,
    ) -> None:
        self.feed_forward = feed_forward
        self.k_p, self.k_r, self.v_max, self.w_max = k_p, k_r, v_max, w_max
        self.damping = damping
        self.close_dist, self.close_angle = close_dist, close_angle
        self.standoff = standoff

    def act(self, sim: BatchedEnv) -> np.ndarray:
        """Actions (N, 7) in [−1, 1] for the sim's current state."""
        n = sim.n
        T_tcp = sim.T_world_tcp()
        T_goal = sim.T_world_obj_est @ sim.T_obj_target
        # approach from behind the grasp along its z axis when far (avoid sweeping through the object)
        e_p = T_goal[:, :3, 3] - T_tcp[:, :3, 3]
        dist = np.linalg.norm(e_p, axis=1)
        pre = T_goal[:, :3, 3] - T_goal[:, :3, 2] * np.clip(dist - 0.02, 0.0, 0.08)[:, None]
        e_p = pre - T_tcp[:, :3, 3]
        R_err = T_goal[:, :3, :3] @ np.swapaxes(T_tcp[:, :3, :3], 1, 2)
        e_r = quat_to_rotvec(mat_to_quat(R_err))
        v_obj = np.nan_to_num(np.asarray(sim.ekf.v, float)) if self.feed_forward else 0.0
        v = self.k_p * e_p + v_obj
        w = self.k_r * e_r
        v *= np.minimum(1.0, self.v_max / (np.linalg.norm(v, axis=1, keepdims=True) + 1e-9))
        w *= np.minimum(1.0, self.w_max / (np.linalg.norm(w, axis=1, keepdims=True) + 1e-9))
        # numerical TCP Jacobian (N, 6, 6)
        eps = 1e-5
        q = sim.q
        Q = np.repeat(q[:, None, :], 7, axis=1)
        Q[:, 1:, :] += eps * np.eye(6)[None]
        T = dh_fk(Q.reshape(-1, 6)).reshape(n, 7, 4, 4) @ sim.T_tool0_tcp
        J = np.zeros((n, 6, 6))
        J[:, :3, :] = np.swapaxes((T[:, 1:, :3, 3] - T[:, :1, :3, 3]) / eps, 1, 2)
        dR = T[:, 1:, :3, :3] @ np.swapaxes(T[:, :1, :3, :3], 2, 3)
        J[:, 3:, :] = np.swapaxes(
            0.5 * np.stack([dR[..., 2, 1] - dR[..., 1, 2], dR[..., 0, 2] - dR[..., 2, 0], dR[..., 1, 0] - dR[..., 0, 1]], -1)
            / eps, 1, 2,
        )
        twist = np.concatenate([v, w], axis=1)
        JJt = J @ np.swapaxes(J, 1, 2) + self.damping * np.eye(6)
        qd = np.einsum("nji,nj->ni", J, np.linalg.solve(JJt, twist[..., None])[..., 0])
        a = np.zeros((n, 7))
        a[:, :6] = np.clip(qd / sim.cmd_scale, -1.0, 1.0)
        angle = np.linalg.norm(e_r, axis=1)
        close = (dist < self.close_dist) & (angle < self.close_angle)
        a[:, 6] = np.where(close, 1.0, -1.0)
        return a
