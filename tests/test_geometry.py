"""SO(3)/SE(3) helpers against scipy and against each other."""

import numpy as np
from scipy.spatial.transform import Rotation

from karl.geometry import (
    invert,
    make_T,
    mat_to_quat,
    quat_apply,
    quat_mul,
    quat_to_mat,
    quat_to_rotvec,
    random_quat,
    rotation_angle_between,
    rotvec_to_quat,
    rpy_to_quat,
    transform_point,
    transform_points,
)

rng = np.random.default_rng(0)


def test_quaternion_matrix_round_trip_and_scipy_agreement():
    q = random_quat(rng, 500)
    R = quat_to_mat(q)
    assert np.allclose(R, Rotation.from_quat(q, scalar_first=True).as_matrix(), atol=1e-12)
    assert np.allclose(mat_to_quat(R), q, atol=1e-12)


def test_exp_log_round_trip_including_small_and_near_pi_angles():
    v = rng.normal(size=(500, 3))
    v = v / np.linalg.norm(v, axis=1, keepdims=True) * rng.uniform(0, np.pi - 1e-6, (500, 1))
    v[:5] *= 1e-10
    assert np.allclose(quat_to_rotvec(rotvec_to_quat(v)), v, atol=1e-9)
    assert np.allclose(Rotation.from_rotvec(v).as_quat(scalar_first=True) * np.sign(rotvec_to_quat(v)[:, :1]),
                       rotvec_to_quat(v), atol=1e-12)


def test_log_of_q_and_minus_q_is_the_same_rotation():
    q = random_quat(rng, 100)
    assert np.allclose(quat_to_rotvec(q), quat_to_rotvec(-q))


def test_composition_and_rotation_of_points():
    a, b = random_quat(rng, 100), random_quat(rng, 100)
    p = rng.normal(size=(100, 3))
    assert np.allclose(quat_apply(quat_mul(a, b), p), quat_apply(a, quat_apply(b, p)), atol=1e-12)
    assert np.allclose(rotation_angle_between(a, a), 0.0, atol=1e-6)


def test_rpy_matches_urdf_convention():
    rpy = rng.uniform(-np.pi, np.pi, (50, 3))
    ref = Rotation.from_euler("xyz", rpy).as_quat(scalar_first=True)
    q = rpy_to_quat(rpy)
    assert np.allclose(np.abs(np.sum(ref * q, axis=1)), 1.0)


def test_transforms_invert_and_map_points():
    T = make_T(rng.normal(size=(20, 3)), random_quat(rng, 20))
    assert np.allclose(invert(T) @ T, np.eye(4), atol=1e-12)
    pts = rng.normal(size=(20, 6, 3))
    back = transform_points(invert(T), transform_points(T, pts))
    assert np.allclose(back, pts, atol=1e-12)
    one = transform_point(T, pts[:, 0])
    assert np.allclose(one, transform_points(T, pts)[:, 0])
    shared = rng.normal(size=(4, 3))  # one point set mapped by every pose
    assert transform_points(T, shared).shape == (20, 4, 3)
