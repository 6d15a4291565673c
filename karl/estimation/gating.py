"""Measurement validity checks and the premature-grasp guard.

Mahalanobis gating itself happens inside the filters (it needs ``S``); this module holds the pieces
that are pure functions: the finite/unit checks on a pose measurement and the grasp guard.

The guard answers "may the gripper close now?" (beyond KARL: its real-robot trials grasped at an
EKF prediction in 6.6 % of complex-scene trials)::

    allowed = time_since_update ≤ fresh_s
              or (pos_sigma3 ≤ max_pos_sigma3 and rot_sigma3 ≤ max_rot_sigma3 and covariance_trusted)

``covariance_trusted`` is False in ``last_observation`` loss mode unless
``trust_stale_covariance`` is set, because re-using a stale pose shrinks the covariance without any
new information.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from karl.estimation.config import EKFConfig, GraspGuardConfig
from karl.geometry.jit import njit


def valid_pose_measurements(
    p_world_obj: ArrayLike, q_world_obj: ArrayLike, valid: ArrayLike | None = None
) -> tuple[NDArray[np.bool_], NDArray[np.float64]]:
    """Which pose measurements may be fused, and their normalised quaternions.

    ``p_world_obj`` (N, 3) m, ``q_world_obj`` (N, 4) wxyz (need not be exactly unit), ``valid``
    (N,) bool from perception (None = all).  A measurement is usable when ``valid`` is set, all 7
    numbers are finite and the quaternion norm is above 1e-6.  Returns ``(ok (N,), q_unit (N, 4))``;
    rows that are not ok get the identity quaternion.
    """
    p = np.ascontiguousarray(p_world_obj, dtype=float)
    q = np.ascontiguousarray(q_world_obj, dtype=float)
    v = np.ones(len(p), np.bool_) if valid is None else np.ascontiguousarray(valid, dtype=np.bool_)
    return _valid_rows(p, q, v)


@njit
def _valid_rows(p, q, valid):
    n = p.shape[0]
    ok = np.zeros(n, np.bool_)
    q_unit = np.zeros((n, 4))
    for i in range(n):
        nq = math.sqrt(q[i, 0] ** 2 + q[i, 1] ** 2 + q[i, 2] ** 2 + q[i, 3] ** 2)
        good = valid[i] and math.isfinite(nq) and nq > 1e-6
        for k in range(3):
            good = good and math.isfinite(p[i, k])
        ok[i] = good
        if good:
            for k in range(4):
                q_unit[i, k] = q[i, k] / nq
        else:
            q_unit[i, 0] = 1.0
    return ok, q_unit


def grasp_allowed(
    time_since_update: ArrayLike,
    pos_sigma3: ArrayLike,
    rot_sigma3: ArrayLike,
    guard: GraspGuardConfig,
    covariance_trusted: bool | ArrayLike = True,
) -> NDArray[np.bool_]:
    """Premature-grasp guard, vectorised.

    ``time_since_update`` s since the last accepted fresh pose, ``pos_sigma3`` m (3σ position
    radius), ``rot_sigma3`` rad (3σ rotation bound), all broadcastable.  Returns a bool array
    (0-d for scalar inputs): the gripper may close.
    """
    t = np.asarray(time_since_update, dtype=float)
    ps = np.asarray(pos_sigma3, dtype=float)
    rs = np.asarray(rot_sigma3, dtype=float)
    fresh = t <= guard.fresh_s
    certain = (ps <= guard.max_pos_sigma3) & (rs <= guard.max_rot_sigma3_rad)
    return fresh | (certain & np.asarray(covariance_trusted, dtype=bool))


class _Belief(Protocol):
    cfg: EKFConfig

    @property
    def time_since_update(self): ...  # noqa: D102

    @property
    def pos_sigma3(self): ...  # noqa: D102

    @property
    def rot_sigma3(self): ...  # noqa: D102


def stale_covariance_trusted(cfg: EKFConfig) -> bool:
    """Whether the guard may trust a covariance that has gone without updates (``covariance_trusted`` of
    :func:`grasp_allowed`): in ``predict_only`` loss mode, or when the config says so."""
    return cfg.loss.mode == "predict_only" or cfg.grasp_guard.trust_stale_covariance


def grasp_allowed_for(ekf: _Belief) -> NDArray[np.bool_]:
    """:func:`grasp_allowed` for a :class:`PoseEKF` or :class:`BatchedPoseEKF` and its own config."""
    cfg = ekf.cfg
    return grasp_allowed(ekf.time_since_update, ekf.pos_sigma3, ekf.rot_sigma3, cfg.grasp_guard,
                         stale_covariance_trusted(cfg))
