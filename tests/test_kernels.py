"""The compiled kernels of the simulator's hot path against the numpy formulas they replace."""

from __future__ import annotations

import numpy as np

from karl.geometry import invert, make_T, mat_to_quat, random_quat
from karl.geometry.jit import make_T_batch, mat_to_quat_batch
from karl.perception.config import load_perception_config
from karl.perception.oracle import frustum_visibility, oracle_observe, perturb_cam
from karl.sim.config import load_camera_config


def test_pose_conversions_match_numpy():
    rng = np.random.default_rng(0)
    q = random_quat(rng, 500)
    p = rng.normal(size=(500, 3))
    T = make_T(p, q)
    np.testing.assert_allclose(make_T_batch(p, q), T, atol=1e-15)
    # include rotations near each branch of the quaternion extraction (angles near π)
    R = T[:, :3, :3].copy()
    R[:4] = [np.diag(d) for d in ([1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1])]
    np.testing.assert_allclose(mat_to_quat_batch(R), mat_to_quat(R), atol=1e-14)
    np.testing.assert_allclose(mat_to_quat_batch(T), mat_to_quat(T[:, :3, :3]), atol=1e-14)


def test_oracle_kernel_matches_the_camera_frame_noise_model():
    rng = np.random.default_rng(1)
    n = 300
    cc, oc = load_camera_config(), load_perception_config().oracle
    T_world_cam = make_T(rng.uniform(-0.2, 0.2, (n, 3)), random_quat(rng, n))
    # objects spread around the optical axis so that some keypoints fall outside the image
    p_cam = np.c_[rng.uniform(-0.3, 0.3, (n, 2)), rng.uniform(0.0, 1.2, n)]
    T_cam_obj = make_T(p_cam, random_quat(rng, n))
    T_world_obj = T_world_cam @ T_cam_obj
    kp = rng.normal(0, 0.05, (6, 3))
    occ = rng.random((n, 6)) < 0.2
    noise = rng.normal(0, [0.01, 0.01, 0.01, 0.05, 0.05, 0.05], (n, 6))
    T_meas, vis = oracle_observe(
        T_world_obj, T_world_cam, rng, keypoints_obj=kp, occluded=occ, noise=noise, cfg=oc, camera_cfg=cc
    )
    Tco = invert(T_world_cam) @ T_world_obj
    vis_kp = frustum_visibility(kp @ np.swapaxes(Tco[:, :3, :3], 1, 2) + Tco[:, None, :3, 3], cc) & ~occ
    want_vis = vis_kp.mean(1) >= cc.min_visible_fraction
    assert 0.1 < want_vis.mean() < 0.9  # both outcomes exercised
    assert np.array_equal(vis, want_vis)
    want = T_world_cam @ perturb_cam(Tco, noise, np.asarray(oc.pos_bias_cam))
    np.testing.assert_allclose(T_meas, want, atol=1e-12)


def test_step_kernels_match_numpy():
    from karl.geometry import rotvec_to_quat, transform_points
    from karl.sim.kinematics import dh_fk
    from karl.sim.arm_frames import arm_frames
    from karl.task.kernels import closure_errors, grasp_errors

    rng = np.random.default_rng(3)
    n = 200
    q = rng.uniform(-np.pi, np.pi, (n, 6))
    base = np.array([0.1, -0.2, 0.05])
    T_tool0_tcp = make_T(rng.normal(size=3) * 0.1, random_quat(rng))
    T_tool0_cam = make_T(rng.normal(size=3) * 0.1, random_quat(rng))
    kp = rng.normal(0, 0.05, (4, 3))
    T0, tcp, cam, P_g = arm_frames(q, base, T_tool0_tcp, T_tool0_cam, kp)
    T_ref = dh_fk(q)
    T_ref[:, :3, 3] += base
    np.testing.assert_allclose(T0, T_ref, atol=1e-14)
    np.testing.assert_allclose(tcp, T_ref @ T_tool0_tcp, atol=1e-14)
    np.testing.assert_allclose(cam, T_ref @ T_tool0_cam, atol=1e-14)
    np.testing.assert_allclose(P_g, transform_points(T_ref, kp), atol=1e-14)

    T_est = make_T(rng.normal(size=(n, 3)) * 0.3, random_quat(rng, n))
    T_tgt = make_T(rng.normal(size=(n, 3)) * 0.05, random_quat(rng, n))
    P_o, dist, rot = grasp_errors(T_est, T_tgt, kp, P_g, tcp)
    P_ref = transform_points(T_est @ T_tgt, kp)
    np.testing.assert_allclose(P_o, P_ref, atol=1e-14)
    np.testing.assert_allclose(dist, np.linalg.norm(P_g - P_ref, axis=2).mean(1), atol=1e-14)
    R_g = (T_est @ T_tgt)[:, :3, :3]
    want_rot = np.arccos(np.clip((np.einsum("nij,nij->n", R_g, tcp[:, :3, :3]) - 1) / 2, -1, 1))
    np.testing.assert_allclose(rot, want_rot, atol=1e-7)

    # symmetric truth: a true pose turned about its own z axis by φ is the same can
    phi = rng.uniform(-np.pi, np.pi, n)
    T_true = T_est.copy()
    T_true[:, :3, :3] = T_est[:, :3, :3] @ make_T(np.zeros((n, 3)), rotvec_to_quat(np.c_[0 * phi, 0 * phi, phi]))[:, :3, :3]
    T_true[:, :3, 3] += 0.01
    e_none = closure_errors(T_true, T_est, T_tgt, kp, P_g, 0)
    np.testing.assert_allclose(e_none, np.linalg.norm(P_g - transform_points(T_true @ T_tgt, kp), axis=2).max(1),
                               atol=1e-14)
    T_shift = T_est.copy()
    T_shift[:, :3, 3] += 0.01  # what the z-symmetric truth must reduce to
    want = np.linalg.norm(P_g - transform_points(T_shift @ T_tgt, kp), axis=2).max(1)
    np.testing.assert_allclose(closure_errors(T_true, T_est, T_tgt, kp, P_g, 1), want, atol=1e-12)
    np.testing.assert_allclose(closure_errors(T_true, T_est, T_tgt, kp, P_g, 2), want, atol=1e-12)


def test_observation_matches_its_layout():
    from karl.task.observation import OBS_BOUND, build_observation

    rng = np.random.default_rng(4)
    n = 50
    P_g, P_o, P_prev = (rng.normal(0, 0.5, (n, 4, 3)) for _ in range(3))
    P_g[0, 0, 0] = 50.0  # clipped
    q, qd = rng.uniform(-3, 3, (n, 6)), rng.normal(0, 2, (n, 6))
    closed = rng.random(n) < 0.5
    lo, hi, vl = -np.full(6, 2 * np.pi), np.full(6, 2 * np.pi), np.full(6, 3.14)
    obs = build_observation(P_g, P_o, P_prev, q, qd, closed, lo, hi, vl)
    want = np.concatenate([
        P_g.reshape(n, 12), (P_g - P_o).reshape(n, 12), (P_o - P_prev).reshape(n, 12),
        2 * (q - lo) / (hi - lo) - 1, qd / vl, closed[:, None].astype(float),
    ], 1)
    np.testing.assert_allclose(obs, np.clip(want, -OBS_BOUND, OBS_BOUND).astype(np.float32), rtol=1e-6)
    assert obs.dtype == np.float32 and obs[0, 0] == OBS_BOUND
    part = np.zeros_like(obs)
    build_observation(P_g, P_o, P_prev, q, qd, closed, lo, hi, vl, out=part, rows=np.array([3, 7]))
    assert np.array_equal(part[[3, 7]], obs[[3, 7]]) and not part[[0, 1, 2, 4]].any()
