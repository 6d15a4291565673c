"""Object-pose estimation: the Kalman-filter layer between perception and control.

* :class:`PoseEKF` — error-state EKF over ``T_world_obj`` and the world-frame twist (fixed Q).
* :class:`BatchedPoseEKF` — N filters in arrays (fixed, or the two-model IMM when adaptive).
* :class:`AdaptivePoseEKF`, :func:`make_pose_filter` — the IMM for one env; pick by config.
* :func:`view_target` — where to point the camera to re-acquire a lost object.
* :func:`look_at_twist` — the TCP twist that turns the wrist camera onto the belief and holds a standoff.
* :func:`grasp_allowed` — the premature-grasp guard.
* :func:`load_ekf_config` — ``karl/config/ekf.toml`` into :class:`EKFConfig`.

Model, state layout and measured figures: ``docs/estimation.md`` and :mod:`karl.estimation.model`.
"""

from karl.estimation.batched import BatchedPoseEKF
from karl.estimation.config import EKFConfig, load_ekf_config
from karl.estimation.ekf import EstimatorStateError, PoseEKF
from karl.estimation.filters import AdaptivePoseEKF, make_pose_filter
from karl.estimation.gating import grasp_allowed, grasp_allowed_for
from karl.estimation.model import (
    STATUS_ACCEPTED,
    STATUS_GATED,
    STATUS_INVALID,
    STATUS_NAMES,
    STATUS_NONE,
    STATUS_REINIT,
    STATUS_STALE,
)
from karl.estimation.recovery import (
    LookAtGains,
    ViewTarget,
    ViewTargetError,
    in_view_mask,
    look_at_twist,
    view_target,
)

__all__ = [
    "AdaptivePoseEKF",
    "BatchedPoseEKF",
    "EKFConfig",
    "EstimatorStateError",
    "PoseEKF",
    "STATUS_ACCEPTED",
    "STATUS_GATED",
    "STATUS_INVALID",
    "STATUS_NAMES",
    "STATUS_NONE",
    "STATUS_REINIT",
    "STATUS_STALE",
    "ViewTarget",
    "ViewTargetError",
    "grasp_allowed",
    "grasp_allowed_for",
    "in_view_mask",
    "load_ekf_config",
    "make_pose_filter",
    "view_target",
    "LookAtGains",
    "look_at_twist",
]
