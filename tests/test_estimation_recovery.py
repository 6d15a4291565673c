"""Recovery view target and the premature-grasp guard."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from karl.estimation import (
    BatchedPoseEKF,
    PoseEKF,
    ViewTargetError,
    grasp_allowed,
    in_view_mask,
    load_ekf_config,
    view_target,
)
from karl.geometry import random_quat

FOV_H, FOV_V = math.radians(70), math.radians(55)
NEAR, FAR = 0.07, 2.0
CFG = load_ekf_config()


def _cam_looking_down(height=0.3):
    T = np.eye(4)
    T[:3, :3] = [[1, 0, 0], [0, -1, 0], [0, 0, -1]]  # OpenCV: +z optical axis = world −z
    T[:3, 3] = [0.5, 0.0, 0.2 + height]
    return T


def _check_rotation(R):
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_target_turns_to_an_out_of_view_cluster():
    rng = np.random.default_rng(0)
    T = _cam_looking_down()
    centre = np.array([0.5 + 0.35, 0.0, 0.2])  # ~49° off the optical axis: outside the 35° half-FoV
    pts = centre + rng.normal(0, 0.02, (300, 3))
    vt = view_target(pts, T, FOV_H, FOV_V, NEAR, FAR)
    assert vt.frac_in_view_current == 0.0
    assert vt.frac_in_view > 0.98
    np.testing.assert_allclose(vt.T_world_cam_target[:3, 3], T[:3, 3])  # position kept
    _check_rotation(vt.T_world_cam_target[:3, :3])
    axis = vt.T_world_cam_target[:3, 2]
    d = vt.p_world_look - T[:3, 3]
    np.testing.assert_allclose(axis, d / np.linalg.norm(d), atol=1e-9)  # looks at the look-at point
    assert np.linalg.norm(vt.p_world_look - centre) < 0.02
    assert math.degrees(vt.rotation_rad) == pytest.approx(math.degrees(math.atan2(0.35, 0.3)), abs=5)


def test_target_prefers_the_heavier_mode_and_keeps_a_good_view():
    rng = np.random.default_rng(1)
    T = _cam_looking_down(0.2)
    a = np.array([0.5 - 0.4, 0.0, 0.2]) + rng.normal(0, 0.01, (70, 3))
    b = np.array([0.5 + 0.4, 0.0, 0.2]) + rng.normal(0, 0.01, (30, 3))
    vt = view_target(np.vstack([a, b]), T, FOV_H, FOV_V, NEAR, FAR)
    assert vt.frac_in_view == pytest.approx(0.7, abs=0.01)
    assert vt.p_world_look[0] < 0.5
    inside = np.array([0.5, 0.0, 0.2]) + rng.normal(0, 0.01, (100, 3))
    vt2 = view_target(inside, T, FOV_H, FOV_V, NEAR, FAR)
    assert vt2.frac_in_view == vt2.frac_in_view_current == 1.0
    assert vt2.rotation_rad < math.radians(3)


def test_mujoco_convention_gives_the_same_target():
    rng = np.random.default_rng(2)
    T_cv = _cam_looking_down()
    T_mj = T_cv.copy()
    T_mj[:3, :3] = T_cv[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # MuJoCo camera: −z optical axis, y up
    pts = np.array([0.75, 0.1, 0.2]) + rng.normal(0, 0.03, (200, 3))
    a = view_target(pts, T_cv, FOV_H, FOV_V, NEAR, FAR)
    b = view_target(pts, T_mj, FOV_H, FOV_V, NEAR, FAR, convention="mujoco")
    assert a.frac_in_view == b.frac_in_view
    np.testing.assert_allclose(a.p_world_look, b.p_world_look, atol=1e-12)
    flip = np.diag([1.0, -1.0, -1.0])
    np.testing.assert_allclose(b.T_world_cam_target[:3, :3], a.T_world_cam_target[:3, :3] @ flip, atol=1e-12)


def test_samples_behind_the_camera_and_bad_inputs():
    T = _cam_looking_down()
    behind = T[:3, 3] + np.array([0.0, 0.0, 0.3]) + np.random.default_rng(3).normal(0, 0.01, (50, 3))
    vt = view_target(behind, T, FOV_H, FOV_V, NEAR, FAR)
    assert vt.frac_in_view == 1.0 and vt.rotation_rad > math.radians(170)
    _check_rotation(vt.T_world_cam_target[:3, :3])
    with pytest.raises(ViewTargetError):
        view_target(np.zeros((0, 3)), T, FOV_H, FOV_V, NEAR, FAR)
    with pytest.raises(ViewTargetError):
        view_target(np.zeros((5, 2)), T, FOV_H, FOV_V, NEAR, FAR)
    with pytest.raises(ViewTargetError):
        view_target(np.zeros((5, 3)), T, 4.0, FOV_V, NEAR, FAR)
    with pytest.raises(ViewTargetError):
        view_target(np.zeros((5, 3)), T, FOV_H, FOV_V, NEAR, FAR, convention="ros")


def test_in_view_mask_frustum_edges():
    R = np.eye(3)
    c = np.zeros(3)
    t = math.tan(FOV_H / 2)
    pts = np.array([[0, 0, 0.5], [0.99 * t * 0.5, 0, 0.5], [1.01 * t * 0.5, 0, 0.5], [0, 0, 0.05],
                    [0, 0, 2.5],
                    [0, 0, -0.5]])
    np.testing.assert_array_equal(in_view_mask(pts, R, c, FOV_H, FOV_V, NEAR, FAR), [1, 1, 0, 0, 0, 0])


def test_view_target_from_a_filter_belief_finds_the_moved_object():
    rng = np.random.default_rng(4)
    ekf = PoseEKF(CFG)
    p = np.array([0.5, 0.0, 0.2])
    v = np.array([0.15, 0.0, 0.0])
    q = random_quat(rng)
    ekf.reset(p_world_obj=p, q_world_obj=q)
    for _ in range(30):
        p = p + v * 0.1
        ekf.predict(0.1)
        ekf.update_pq(p + rng.normal(0, 0.005, 3), q)
    T = np.eye(4)
    T[:3, :3] = [[1, 0, 0], [0, -1, 0], [0, 0, -1]]
    T[:3, 3] = p + [0, 0, 0.12]  # close to the object at the last sighting
    for _ in range(10):  # 1 s blackout: the object moves 15 cm
        p = p + v * 0.1
        ekf.predict(0.1)
        ekf.update(None)
    assert not in_view_mask(p[None], T[:3, :3], T[:3, 3], FOV_H, FOV_V, NEAR, FAR)[0]
    ps, _ = ekf.sample(128, rng)
    vt = view_target(ps, T, FOV_H, FOV_V, NEAR, FAR)
    assert vt.frac_in_view > 0.9
    assert in_view_mask(p[None], vt.T_world_cam_target[:3, :3], T[:3, 3], FOV_H, FOV_V, NEAR, FAR)[0]


def test_grasp_guard_rules():
    g = CFG.grasp_guard
    big, small = 2 * g.max_pos_sigma3, 0.5 * g.max_pos_sigma3
    rsmall = 0.5 * g.max_rot_sigma3_rad
    assert grasp_allowed(0.0, big, 1.0, g)  # freshly observed
    assert grasp_allowed(1.0, small, rsmall, g)  # certain enough
    assert not grasp_allowed(1.0, big, rsmall, g)
    assert not grasp_allowed(1.0, small, 2 * g.max_rot_sigma3_rad, g)
    assert not grasp_allowed(1.0, small, rsmall, g, covariance_trusted=False)
    out = grasp_allowed(np.array([0.0, 1.0, 1.0]), np.array([big, small, big]), np.full(3, rsmall), g)
    np.testing.assert_array_equal(out, [True, True, False])


@pytest.mark.parametrize("mode", ["predict_only", "last_observation"])
def test_grasp_guard_closes_during_tracking_loss(mode):
    cfg = dataclasses.replace(CFG, loss=dataclasses.replace(CFG.loss, mode=mode))
    rng = np.random.default_rng(5)
    b = BatchedPoseEKF(4, cfg, adaptive=False)
    p = np.tile([0.5, 0.0, 0.2], (4, 1))
    q = random_quat(rng, 4)
    v = np.array([0.05, 0.0, 0.0])
    b.update(p, q)
    for _ in range(30):
        p = p + v * 0.1
        b.predict(0.1)
        b.update(p + rng.normal(0, 0.005, (4, 3)), q)
    assert b.grasp_allowed().all()
    allowed = []
    for _ in range(10):
        b.predict(0.1)
        b.update(None, None)
        allowed.append(b.grasp_allowed().copy())
    assert allowed[0].all()  # 0.1 s old: still fresh
    assert not allowed[-1].any()  # after 1 s of prediction no grasp (KARL's premature grasps)
