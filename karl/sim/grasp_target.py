"""Batched choice of the target grasp for the env's hot path.

Cost of grasp g for env n: ``|p_tcp − p_grasp| + rot_weight · angle(R_tcp, R_grasp)``
(m + m/rad · rad), computed in the object frame so the (N, G) table needs no per-grasp
world transforms.  The grasp set passed in already contains both 180° flips of every
grasp, which makes the choice symmetric for the 2F-85.  Hysteresis: an env keeps its
current grasp unless another is cheaper by ``margin`` (m), so the target does not flicker
under pose noise.  Grasps approaching from below the table plane (approach z-component
above ``max_up``) are excluded.
"""

from __future__ import annotations

import numpy as np

from karl.geometry import invert


def grasp_costs(
    T_world_obj: np.ndarray, T_world_tcp: np.ndarray, T_obj_grasp: np.ndarray, rot_weight: float = 0.1
) -> np.ndarray:
    """(N, G) SE(3) distance between each env's TCP and each grasp."""
    T_obj_tcp = invert(T_world_obj) @ T_world_tcp  # (N, 4, 4)
    dp = np.linalg.norm(T_obj_tcp[:, None, :3, 3] - T_obj_grasp[None, :, :3, 3], axis=2)
    tr = np.einsum("gij,nij->ng", T_obj_grasp[:, :3, :3], T_obj_tcp[:, :3, :3])
    ang = np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))
    return dp + rot_weight * ang


def select_target_grasps(
    T_world_obj: np.ndarray,
    T_world_tcp: np.ndarray,
    T_obj_grasp: np.ndarray,
    current: np.ndarray | None,
    *,
    rot_weight: float = 0.1,
    margin: float = 0.02,
    max_up: float = 0.3,
) -> np.ndarray:
    """Index (N,) of the grasp each env should aim for (see module docstring)."""
    cost = grasp_costs(T_world_obj, T_world_tcp, T_obj_grasp, rot_weight)
    approach_z = np.einsum("nj,gj->ng", T_world_obj[:, 2, :3], T_obj_grasp[:, :3, 2])
    cost = np.where(approach_z > max_up, np.inf, cost)
    best = np.argmin(cost, axis=1)
    if current is None:
        return best
    rows = np.arange(cost.shape[0])
    keep = cost[rows, current] <= cost[rows, best] + margin
    return np.where(keep, current, best)
