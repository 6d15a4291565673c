"""Single error-state EKF: SO(3) helpers, Jacobians, filterpy cross-check, gating, loss modes."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter

from karl.errors import KarlError
from karl.estimation import (
    STATUS_GATED,
    STATUS_INVALID,
    STATUS_REINIT,
    STATUS_STALE,
    PoseEKF,
    load_ekf_config,
)
from karl.estimation.ekf import _exp, _log, _qmul, _rot_jl_rows
from karl.estimation.model import process_noise, rot_and_left_jacobian
from karl.geometry import (
    make_T,
    quat_conj,
    quat_mul,
    quat_to_rotvec,
    random_quat,
    rotation_angle_between,
    rotvec_to_quat,
)

CFG = load_ekf_config()
DT = 0.1


def _cfg(**loss):
    return dataclasses.replace(CFG, loss=dataclasses.replace(CFG.loss, **loss))


def _rotvecs(rng, n=50):
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    ang = np.r_[rng.uniform(0, np.pi, n - 6), 0.0, 1e-9, 1e-5, np.pi - 1e-7, np.pi, 2e-4]
    return v * ang[:, None]


def _boxminus(xa, xb):
    """12-D error ``xa ⊟ xb`` for nominal 13-vectors."""
    return np.r_[
        xa[0:3] - xb[0:3],
        quat_to_rotvec(quat_mul(xa[3:7], quat_conj(xb[3:7]))),
        xa[7:10] - xb[7:10],
        xa[10:13] - xb[10:13],
    ]


def _boxplus(x, d):
    q = quat_mul(rotvec_to_quat(d[3:6]), x[3:7])
    return np.r_[x[0:3] + d[0:3], q, x[7:10] + d[6:9], x[10:13] + d[9:12]]


def _tracking_filter(rng, cfg=CFG, steps=30, v=(0.05, 0.0, 0.0)):
    """A filter that tracked a constant-velocity object for ``steps`` steps; returns (ekf, p, q, v)."""
    ekf = PoseEKF(cfg)
    p = np.array([0.5, 0.0, 0.2])
    q = random_quat(rng)
    v = np.asarray(v, float)
    ekf.reset(p_world_obj=p, q_world_obj=q)
    for _ in range(steps):
        p = p + v * DT
        ekf.predict(DT)
        ekf.update_pq(p + rng.normal(0, 0.005, 3), quat_mul(rotvec_to_quat(rng.normal(0, 0.03, 3)), q))
    return ekf, p, q, v


def test_scalar_helpers_match_geometry():
    rng = np.random.default_rng(0)
    for phi in _rotvecs(rng):
        np.testing.assert_allclose(_exp(*phi), rotvec_to_quat(phi), atol=1e-15)
        q = rotvec_to_quat(phi)
        r = np.array(_log(*q))
        g = quat_to_rotvec(q)
        if np.linalg.norm(phi) < np.pi - 1e-6:
            np.testing.assert_allclose(r, g, atol=1e-12)
        else:  # at π, ±axis are the same rotation
            assert rotation_angle_between(rotvec_to_quat(r), rotvec_to_quat(g)) < 1e-6
        R, J = rot_and_left_jacobian(phi)
        Rs, Js = _rot_jl_rows(*phi, 0.3)
        np.testing.assert_allclose(Rs, R, atol=1e-14)
        np.testing.assert_allclose(Js, 0.3 * J, atol=1e-14)
    a, b = random_quat(rng, 2)
    np.testing.assert_allclose(_qmul(*a, *b), quat_mul(a, b), atol=1e-15)


def test_left_jacobian_and_rotation_by_finite_differences():
    rng = np.random.default_rng(1)
    h = 1e-6
    for phi in _rotvecs(rng, 12)[:-3]:
        R, J = rot_and_left_jacobian(phi)
        from karl.geometry import quat_to_mat

        np.testing.assert_allclose(R, quat_to_mat(rotvec_to_quat(phi)), atol=1e-12)
        Jn = np.empty((3, 3))
        q0 = rotvec_to_quat(phi)
        for k in range(3):
            e = np.zeros(3)
            e[k] = h
            dp = quat_to_rotvec(quat_mul(rotvec_to_quat(phi + e), quat_conj(q0)))
            dm = quat_to_rotvec(quat_mul(rotvec_to_quat(phi - e), quat_conj(q0)))
            Jn[:, k] = (dp - dm) / (2 * h)  # exp(φ + ε) ≈ exp(J_l ε) exp(φ)
        np.testing.assert_allclose(J, Jn, atol=1e-6)


def test_transition_matrix_matches_finite_differences():
    rng = np.random.default_rng(2)
    ekf = PoseEKF(CFG)
    ekf.reset(p_world_obj=[0.3, -0.1, 0.4], q_world_obj=random_quat(rng), v_world=[0.1, -0.05, 0.02],
              w_world=[1.5, -0.7, 2.2])
    x0 = ekf.x.copy()
    dt = 0.2

    def f(x):
        e = PoseEKF(CFG)
        e.reset(p_world_obj=x[0:3], q_world_obj=x[3:7], v_world=x[7:10], w_world=x[10:13])
        e.predict(dt)
        return e.x

    fx0 = f(x0)
    Fn = np.empty((12, 12))
    h = 1e-6
    for k in range(12):
        d = np.zeros(12)
        d[k] = h
        Fn[:, k] = (_boxminus(f(_boxplus(x0, d)), fx0) - _boxminus(f(_boxplus(x0, -d)), fx0)) / (2 * h)
    ekf.predict(dt)
    np.testing.assert_allclose(ekf.F, Fn, atol=2e-6)


def test_prior_equals_prediction_and_snapshots():
    rng = np.random.default_rng(3)
    ekf, _, _, _ = _tracking_filter(rng)
    x, P = ekf.x.copy(), ekf.P.copy()
    ekf.predict(DT)
    p, q, v, w = x[0:3], x[3:7], x[7:10], x[10:13]
    np.testing.assert_allclose(ekf.x_prior[0:3], p + v * DT, atol=1e-15)
    np.testing.assert_allclose(ekf.x_prior[3:7], quat_mul(rotvec_to_quat(w * DT), q), atol=1e-14)
    expected = ekf.F @ P @ ekf.F.T + process_noise(DT, CFG.noise)
    np.testing.assert_allclose(ekf.P_prior, expected, rtol=1e-12, atol=1e-18)
    np.testing.assert_array_equal(ekf.x_prior, ekf.x)
    prior = ekf.x_prior.copy()
    assert ekf.update_pq(ekf.x[0:3] + 0.002, ekf.x[3:7])
    np.testing.assert_array_equal(ekf.x_prior, prior)  # the prior snapshot is not overwritten
    np.testing.assert_array_equal(ekf.x_post, ekf.x)
    assert not np.array_equal(ekf.x_post, ekf.x_prior)


def test_cross_check_against_filterpy_ekf():
    """Linear-algebra part equals filterpy's ExtendedKalmanFilter on the error state."""
    rng = np.random.default_rng(4)
    ekf, p, q, _ = _tracking_filter(rng, steps=7)
    P_before = ekf.P.copy()
    ekf.predict(DT)
    fp = ExtendedKalmanFilter(dim_x=12, dim_z=6)
    fp.x = np.zeros((12, 1))  # error state, re-centred
    fp.P = P_before.copy()
    fp.F = ekf.F.copy()
    fp.Q = ekf.Q.copy()
    fp.predict()
    np.testing.assert_allclose(fp.P, ekf.P_prior, rtol=1e-12, atol=1e-20)
    z_p = p + np.array([0.004, -0.003, 0.002])
    z_q = quat_mul(rotvec_to_quat([0.01, -0.02, 0.015]), q)
    assert ekf.update_pq(z_p, z_q)
    H = np.hstack([np.eye(6), np.zeros((6, 6))])
    fp.update(ekf.y.reshape(6, 1), HJacobian=lambda x: H, Hx=lambda x: np.zeros((6, 1)), R=ekf.R)
    np.testing.assert_allclose(fp.x.ravel(), ekf.dx, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(fp.K, ekf.K, rtol=1e-9, atol=1e-15)
    assert fp.mahalanobis == pytest.approx(ekf.mahalanobis, rel=1e-10)
    # ours additionally applies the reset Jacobian G = I + ½[δθ]× on the δθ block
    a = 0.5 * ekf.dx[3:6]
    G = np.eye(12)
    G[3:6, 3:6] += np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    np.testing.assert_allclose(G @ fp.P @ G.T, ekf.P_post, rtol=1e-9, atol=1e-20)


def test_joseph_update_keeps_P_symmetric_positive_definite():
    rng = np.random.default_rng(5)
    ekf, p, q, v = _tracking_filter(rng, steps=200, v=(0.1, -0.05, 0.0))
    np.testing.assert_array_equal(ekf.P, ekf.P.T)
    assert np.linalg.eigvalsh(ekf.P).min() > 0.0
    assert abs(np.linalg.norm(ekf.x[3:7]) - 1.0) < 1e-14


def test_quaternion_double_cover_gives_identical_update():
    rng = np.random.default_rng(6)
    a, p, q, _ = _tracking_filter(rng)
    b = PoseEKF(CFG)
    b.reset(p_world_obj=a.x[0:3], q_world_obj=a.x[3:7], v_world=a.x[7:10], w_world=a.x[10:13], P=a.P)
    b.x = a.x.copy()
    zq = quat_mul(rotvec_to_quat([0.02, 0.01, -0.01]), q)
    for e, s in ((a, 1.0), (b, -1.0)):
        e.predict(DT)
        e.update_pq(p, s * zq)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.P, b.P)


@pytest.mark.parametrize("eps", [1e-3, 1e-6, 0.0])
def test_rotation_residual_wraps_exactly_at_pi(eps):
    ax = np.array([0.3, -0.5, 0.8])
    ax /= np.linalg.norm(ax)
    ekf = PoseEKF(CFG)
    ekf.reset(p_world_obj=np.zeros(3), q_world_obj=rotvec_to_quat((np.pi - eps) * ax))
    z = rotvec_to_quat(-(np.pi - eps) * ax)  # = rotation by π + eps about ax
    d = ekf.mahalanobis_pq(np.zeros(3), z)
    ekf.update_pq(np.zeros(3), z)
    np.testing.assert_allclose(ekf.y[3:6], 2 * eps * ax, atol=1e-12)
    assert d == pytest.approx(ekf.mahalanobis, rel=1e-9, abs=1e-12)


def test_outlier_is_gated_and_never_accepts_nan():
    rng = np.random.default_rng(7)
    ekf, p, q, v = _tracking_filter(rng)
    ekf.predict(DT)
    prior = ekf.x.copy()
    assert not ekf.update_pq(p + v * DT + np.array([0.2, 0.0, 0.0]), q)  # 20 cm pose jump
    assert ekf.last_status == STATUS_GATED
    np.testing.assert_array_equal(ekf.x, prior)
    assert ekf.mahalanobis > math.sqrt(16.8)
    for bad_p, bad_q in [([np.nan, 0, 0], q), (p, [np.inf, 0, 0, 0]), (p, [0, 0, 0, 0])]:
        P_before, t = ekf.P.copy(), ekf.time_since_update
        assert not ekf.update_pq(bad_p, bad_q)
        assert ekf.last_status == STATUS_INVALID
        np.testing.assert_array_equal(ekf.P, P_before)
        assert ekf.time_since_update == t
    T = make_T(p, q)
    T[0, 0] = np.nan
    assert not ekf.update(T)
    assert np.isfinite(ekf.x).all() and np.isfinite(ekf.P).all()


def test_persistent_disagreement_reinitialises_with_two_point_velocity():
    rng = np.random.default_rng(8)
    ekf, p, q, v = _tracking_filter(rng)
    v_new = np.array([0.0, 0.6, 0.0])  # a sudden 60 cm/s: the gate rejects it at first
    n = CFG.gating.reinit_after_rejections
    statuses = []
    for _ in range(n + 1):
        p = p + v_new * DT
        ekf.predict(DT)
        ekf.update_pq(p, q)
        statuses.append(ekf.last_status)
    assert statuses[:n] == [STATUS_GATED] * n and statuses[n] == STATUS_REINIT
    np.testing.assert_allclose(ekf.x[0:3], p, atol=1e-12)
    np.testing.assert_allclose(ekf.x[7:10], v_new, atol=1e-9)  # (z − z_prev) / dt
    assert rotation_angle_between(ekf.x[3:7], q) < math.radians(5)  # rotation block kept
    for _ in range(10):
        p = p + v_new * DT
        ekf.predict(DT)
        assert ekf.update_pq(p + rng.normal(0, 0.005, 3), q)
    assert np.linalg.norm(ekf.x[0:3] - p) < 0.01


def test_predict_only_uncertainty_grows():
    rng = np.random.default_rng(9)
    ekf, p, q, v = _tracking_filter(rng, cfg=_cfg(mode="predict_only"))
    x0 = ekf.x.copy()
    s = [ekf.pos_sigma3]
    r = [ekf.rot_sigma3]
    for k in range(10):
        ekf.predict(DT)
        assert not ekf.update(None)
        s.append(ekf.pos_sigma3)
        r.append(ekf.rot_sigma3)
    assert np.all(np.diff(s) > 0) and np.all(np.diff(r) > 0)
    assert ekf.time_since_update == pytest.approx(10 * DT)
    np.testing.assert_allclose(ekf.x[0:3], x0[0:3] + 10 * DT * x0[7:10], atol=1e-12)


def test_last_observation_mode_reuses_the_last_pose():
    rng = np.random.default_rng(10)
    ekf, p, q, v = _tracking_filter(rng, cfg=_cfg(mode="last_observation"))
    z_last = ekf._z_last
    s0 = ekf.pos_sigma3
    for _ in range(5):
        ekf.predict(DT)
        assert not ekf.update(None)
        assert ekf.last_status == STATUS_STALE
    assert ekf.time_since_update == pytest.approx(5 * DT)
    assert ekf.pos_sigma3 <= s0 * 1.01  # stale updates keep shrinking the covariance
    # the estimate is pulled back towards the last observation (it lags the moving object)
    z = np.array(z_last[:3])
    assert np.linalg.norm(ekf.x[0:3] - z) < np.linalg.norm(p + 5 * DT * v - z)


def test_samples_match_the_belief():
    rng = np.random.default_rng(11)
    ekf, _, _, _ = _tracking_filter(rng)
    for _ in range(5):
        ekf.predict(DT)
    ps, qs = ekf.sample(20000, rng)
    assert ps.shape == (20000, 3) and qs.shape == (20000, 4)
    np.testing.assert_allclose(ps.mean(0), ekf.x[0:3], atol=4 * math.sqrt(ekf.P[0, 0] / 20000) + 1e-12)
    np.testing.assert_allclose(np.cov(ps.T), ekf.P[0:3, 0:3], atol=0.05 * ekf.P[0:3, 0:3].max())
    e = quat_to_rotvec(quat_mul(qs, quat_conj(ekf.x[3:7])))
    np.testing.assert_allclose(np.cov(e.T), ekf.P[3:6, 3:6], atol=0.05 * ekf.P[3:6, 3:6].max())
    np.testing.assert_allclose(np.linalg.norm(qs, axis=1), 1.0, atol=1e-12)


def test_update_with_T_is_a_textbook_error_state_update():
    """``update(T)`` against a reference written here from the equations, with scipy's rotations for the
    SO(3) parts (not the filter's own helpers): residual [p_z − p, log(R_z R⁻¹)], K = P Hᵀ S⁻¹,
    Joseph-form P⁺, re-centring q ← exp(δθ) ⊗ q with the reset Jacobian G = I + ½[δθ]×."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(12)
    q0 = random_quat(rng)
    ekf = PoseEKF(CFG)
    T0 = make_T([0.1, 0.2, 0.3], q0)
    assert ekf.update(T0) and ekf.initialized and ekf.last_status == STATUS_REINIT
    np.testing.assert_allclose(ekf.T_world_obj, T0, atol=1e-12)  # the first pose initialises
    R0 = Rotation.from_quat(np.roll(q0, -1))  # scipy: (x, y, z, w)
    for k in range(1, 6):
        R_true = Rotation.from_rotvec([0.0, 0.0, 0.02 * k]) * R0
        T = np.eye(4)
        T[:3, :3] = (Rotation.from_rotvec(rng.normal(0, 0.01, 3)) * R_true).as_matrix()
        T[:3, 3] = [0.1 + 0.01 * k, 0.2, 0.3] + rng.normal(0, 0.002, 3)
        ekf.predict(DT)
        x, P = ekf.x.copy(), ekf.P.copy()
        R_prior = Rotation.from_quat(np.roll(x[3:7], -1))
        y = np.concatenate([T[:3, 3] - x[:3], (Rotation.from_matrix(T[:3, :3]) * R_prior.inv()).as_rotvec()])
        H = np.hstack([np.eye(6), np.zeros((6, 6))])
        S = H @ P @ H.T + ekf.R
        K = np.linalg.solve(S, H @ P).T
        dx = K @ y
        I_KH = np.eye(12) - K @ H
        P_post = I_KH @ P @ I_KH.T + K @ ekf.R @ K.T
        a = 0.5 * dx[3:6]
        G = np.eye(12)
        G[3:6, 3:6] += np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
        assert ekf.update(T), k
        np.testing.assert_allclose(ekf.x[:3], x[:3] + dx[:3], atol=1e-12)
        R_post = Rotation.from_rotvec(dx[3:6]) * R_prior
        assert (Rotation.from_quat(np.roll(ekf.x[3:7], -1)) * R_post.inv()).magnitude() < 1e-10
        np.testing.assert_allclose(ekf.x[7:], x[7:] + dx[6:], atol=1e-12)
        np.testing.assert_allclose(ekf.P, G @ P_post @ G.T, rtol=1e-8, atol=1e-18)
        assert ekf.nis == pytest.approx(float(y @ np.linalg.solve(S, y)), rel=1e-8)  # Mahalanobis²
    np.testing.assert_allclose(ekf.T_world_obj, make_T(ekf.p_world_obj, ekf.q_world_obj))


def test_usage_errors_are_karl_errors():
    ekf = PoseEKF(CFG)
    with pytest.raises(KarlError):
        ekf.predict(DT)
    assert not ekf.update(None) and not ekf.initialized
    assert ekf.is_lost and not ekf.grasp_allowed()
    with pytest.raises(KarlError):
        ekf.update(np.eye(3))
    ekf.reset(np.eye(4))
    with pytest.raises(KarlError):
        ekf.predict(0.0)
    with pytest.raises(KarlError):
        ekf.update_pq([0, 0], [1, 0, 0, 0])
    with pytest.raises(KarlError):
        ekf.reset(p_world_obj=[np.nan, 0, 0], q_world_obj=[1, 0, 0, 0])
