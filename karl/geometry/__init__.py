"""SE(3)/SO(3) helpers.

Conventions used across karl:

* ``T_a_b`` is the 4x4 homogeneous pose of frame *b* expressed in frame *a*; inner
  letters cancel: ``T_world_obj = T_world_cam @ T_cam_obj``.
* Quaternions are scalar-first ``(w, x, y, z)``, as MuJoCo stores them.
* Rotation vectors (axis * angle, radians) are used for errors and filter deltas.
* Every function accepts a leading batch shape ``(..., k)`` unless stated otherwise.
"""

from karl.geometry.rotations import (
    mat_to_quat,
    quat_apply,
    quat_conj,
    quat_mul,
    quat_normalize,
    quat_to_mat,
    quat_to_rotvec,
    random_quat,
    rotation_angle_between,
    rotvec_to_quat,
    rpy_to_quat,
)
from karl.geometry.transforms import (
    T_to_pq,
    compose,
    invert,
    make_T,
    transform_point,
    transform_points,
)

__all__ = [
    "compose",
    "invert",
    "make_T",
    "mat_to_quat",
    "quat_apply",
    "quat_conj",
    "quat_mul",
    "quat_normalize",
    "quat_to_mat",
    "quat_to_rotvec",
    "random_quat",
    "rotation_angle_between",
    "rotvec_to_quat",
    "rpy_to_quat",
    "T_to_pq",
    "transform_point",
    "transform_points",
]
