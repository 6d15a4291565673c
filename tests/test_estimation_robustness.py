"""Robustness: 10⁶ predict/update steps with dropouts, outliers, NaN and fast spins."""

from __future__ import annotations

import math

import numpy as np

from karl.estimation import BatchedPoseEKF, PoseEKF, load_ekf_config
from karl.geometry import quat_mul, random_quat, rotation_angle_between, rotvec_to_quat

CFG = load_ekf_config()


def _check(b: BatchedPoseEKF):
    Pa = b.P_ang
    np.testing.assert_array_equal(Pa, np.swapaxes(Pa, 1, 2))  # symmetric exactly
    assert np.linalg.eigvalsh(Pa).min() > 0.0
    C = b.C_lin  # translational block C ⊗ I₃, C = [[a, b], [b, d]]
    assert (C[:, 0] > 0).all() and (C[:, 2] > 0).all() and (C[:, 0] * C[:, 2] - C[:, 1] ** 2 > 0).all()
    np.testing.assert_allclose(np.linalg.norm(b.q, axis=1), 1.0, atol=1e-12)
    assert np.isfinite(b.p).all() and np.isfinite(b.v).all() and np.isfinite(b.w).all()


def test_million_steps_keep_covariance_spd_and_quaternions_unit():
    rng = np.random.default_rng(0)
    n, steps, dt = 1024, 1000, 0.05  # 1024 envs × 1000 steps = 1.02e6 filter steps
    b = BatchedPoseEKF(n, CFG, adaptive=False)
    p = rng.normal(0, 0.2, (n, 3))
    q = random_quat(rng, n)
    v = rng.normal(0, 0.05, (n, 3))
    w = rng.normal(0, 1.0, (n, 3))
    w[: n // 4] *= 6.0  # a quarter spins fast: many wraps through ±π
    b.update(p, q)
    lost = np.zeros(n, bool)
    for k in range(steps):
        p = p + v * dt
        q = quat_mul(rotvec_to_quat(w * dt), q)
        # bursty dropouts: each env enters / leaves a lost phase at random
        lost ^= rng.random(n) < np.where(lost, 0.1, 0.03)
        zp = p + rng.normal(0, 0.005, (n, 3))
        zq = quat_mul(rotvec_to_quat(rng.normal(0, 0.03, (n, 3))), q)
        out = rng.random(n) < 0.02
        zp[out] += rng.normal(0, 0.3, (out.sum(), 3))  # perception outliers
        zq[rng.random(n) < 0.01] = np.nan
        zq = np.where(rng.random((n, 1)) < 0.5, -zq, zq)
        b.predict(dt)
        b.update(zp, zq, ~lost)
        if k % 100 == 99:
            _check(b)
    _check(b)
    seen = ~lost & (b.time_since_update < 0.2)
    err = np.linalg.norm(b.p - p, axis=1)[seen]
    assert np.median(err) < 0.005
    rot = rotation_angle_between(b.q, q)[seen]
    assert np.median(rot) < math.radians(2.0)


def test_single_filter_long_run_through_pi():
    rng = np.random.default_rng(1)
    ekf = PoseEKF(CFG)
    q = random_quat(rng)
    w = np.array([0.0, 0.0, 2 * np.pi])  # one turn per second
    ekf.reset(p_world_obj=np.zeros(3), q_world_obj=q)
    worst = 0.0
    for k in range(20000):
        q = quat_mul(rotvec_to_quat(w * 0.05), q)
        ekf.predict(0.05)
        if k % 7 != 3:
            ekf.update_pq(rng.normal(0, 0.005, 3), quat_mul(rotvec_to_quat(rng.normal(0, 0.03, 3)), q))
        if k > 200:
            worst = max(worst, rotation_angle_between(ekf.q_world_obj, q))
    np.testing.assert_array_equal(ekf.P, ekf.P.T)
    assert np.linalg.eigvalsh(ekf.P).min() > 0
    assert abs(np.linalg.norm(ekf.x[3:7]) - 1.0) < 1e-14
    assert worst < math.radians(6)
    np.testing.assert_allclose(ekf.w_world, w, atol=0.05)
