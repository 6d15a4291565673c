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
from karl.sim.kinematics import dls_joint_velocities, tcp_jacobian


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
        twist = np.concatenate([v, w], axis=1)
        qd = dls_joint_velocities(tcp_jacobian(sim.q, sim.T_tool0_tcp), twist, self.damping)
        a = np.zeros((n, 7))
        a[:, :6] = np.clip(qd / sim.cmd_scale, -1.0, 1.0)
        angle = np.linalg.norm(e_r, axis=1)
        close = (dist < self.close_dist) & (angle < self.close_angle)
        a[:, 6] = np.where(close, 1.0, -1.0)
        return a
