"""Batched filter: numerically equal to the single filter; API; IMM variant."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from karl.errors import KarlError
from karl.estimation import (
    STATUS_ACCEPTED,
    STATUS_GATED,
    STATUS_INVALID,
    STATUS_NONE,
    STATUS_REINIT,
    STATUS_STALE,
    AdaptivePoseEKF,
    BatchedPoseEKF,
    PoseEKF,
    load_ekf_config,
    make_pose_filter,
)
from karl.estimation.kernels import innovation_rows
from karl.estimation.scenarios import noisy_measurements, speed_change_tracks
from karl.geometry import quat_mul, random_quat, rotvec_to_quat

CFG = load_ekf_config()
DT = 0.1


def _cfg(mode):
    return dataclasses.replace(CFG, loss=dataclasses.replace(CFG.loss, mode=mode))


@pytest.mark.parametrize("mode", ["predict_only", "last_observation"])
def test_batched_equals_single_filter(mode):
    """Same inputs -> same states, covariances, statuses (dropouts, outliers, jumps, NaN, fast spins)."""
    cfg = _cfg(mode)
    rng = np.random.default_rng(0)
    n, steps = 12, 250
    b = BatchedPoseEKF(n, cfg, adaptive=False)
    singles = [PoseEKF(cfg) for _ in range(n)]
    p = rng.normal(0, 0.2, (n, 3))
    q = random_quat(rng, n)
    v = rng.normal(0, 0.05, (n, 3))
    w = rng.normal(0, 1.0, (n, 3))
    w[0] = [0.0, 0.0, 6.0]  # fast spin through ±π every ~0.5 s
    seen: set[tuple[int, int]] = set()
    for k in range(steps):
        p = p + v * DT
        q = quat_mul(rotvec_to_quat(w * DT), q)
        zp = p + rng.normal(0, 0.005, (n, 3))
        zq = quat_mul(rotvec_to_quat(rng.normal(0, 0.03, (n, 3))), q)
        valid = rng.random(n) > 0.3
        valid[1] = (k // 20) % 2 == 0  # long dropouts
        if k % 37 == 5:
            zp[2] += 0.3  # single outlier
        if 100 <= k < 106:
            zp[3] += 0.25 * (k - 99)  # persistent jump -> re-initialisation
        if k % 29 == 3:
            zp[4, 1] = np.nan
        zq = np.where(rng.random((n, 1)) < 0.5, -zq, zq)  # double cover
        if k == 0:
            acc = b.update(zp, zq, valid)
            res = [s.update_pq(zp[i], zq[i]) if valid[i] else s.update_pq(None, None)
                   for i, s in enumerate(singles)]
        else:
            b.predict(DT)
            acc = b.update(zp, zq, valid)
            res = []
            for i, s in enumerate(singles):
                if s.initialized:
                    s.predict(DT)
                res.append(s.update_pq(zp[i], zq[i]) if valid[i] else s.update_pq(None, None))
        np.testing.assert_array_equal(acc, res)
        np.testing.assert_array_equal(b.status, [s.last_status for s in singles])
        seen.update(zip(range(n), b.status.tolist()))
        if k % 10 == 0 or k > steps - 3:
            P = b.P
            for i, s in enumerate(singles):
                if not s.initialized:
                    continue
                np.testing.assert_allclose(b.p[i], s.x[0:3], atol=1e-12)
                np.testing.assert_allclose(b.q[i], s.x[3:7], atol=1e-12)
                np.testing.assert_allclose(b.v[i], s.x[7:10], atol=1e-11)
                np.testing.assert_allclose(b.w[i], s.x[10:13], atol=1e-10)
                np.testing.assert_allclose(P[i], s.P, rtol=1e-9, atol=1e-13 * np.abs(s.P).max())
                assert b.time_since_update[i] == pytest.approx(s.time_since_update)
                assert b.pos_sigma3[i] == pytest.approx(s.pos_sigma3, rel=1e-9)
                assert b.rot_sigma3[i] == pytest.approx(s.rot_sigma3, rel=1e-9)
    assert (3, STATUS_REINIT) in seen and (2, STATUS_GATED) in seen and (4, STATUS_INVALID) in seen
    assert ((1, STATUS_STALE) in seen) == (mode == "last_observation")


def test_reset_by_mask_indices_and_first_measurement():
    rng = np.random.default_rng(1)
    n = 5
    b = BatchedPoseEKF(n, CFG, adaptive=False)
    assert not b.initialized.any() and np.isinf(b.time_since_update).all()
    assert not b.grasp_allowed().any()
    T = np.tile(np.eye(4), (2, 1, 1))
    T[:, :3, 3] = [[0.1, 0, 0], [0.2, 0, 0]]
    b.reset(np.array([True, False, True, False, False]), T)
    b.reset([4], p_world_obj=[[0.4, 0, 0]], q_world_obj=[[0, 1, 0, 0]], v_world=[[0.1, 0, 0]])
    np.testing.assert_array_equal(b.initialized, [True, False, True, False, True])
    np.testing.assert_allclose(b.mean_pos[[0, 2, 4], 0], [0.1, 0.2, 0.4])
    np.testing.assert_allclose(b.mean_vel[4], [0.1, 0, 0])
    b.predict(DT)
    zp = rng.normal(size=(n, 3))
    zq = random_quat(rng, n)
    valid = np.array([False, True, False, False, False])
    acc = b.update(zp, zq, valid)
    np.testing.assert_array_equal(acc, [False, True, False, False, False])  # env 1 initialised from its pose
    assert b.status[1] == STATUS_REINIT and b.status[3] == STATUS_NONE
    np.testing.assert_allclose(b.p[1], zp[1])
    b.invalidate([1])
    assert not b.initialized[1] and b.is_lost[1]
    assert b.T_world_obj.shape == (n, 4, 4) and b.P.shape == (n, 12, 12)
    ps, qs = b.sample(7, rng)
    assert ps.shape == (n, 7, 3) and qs.shape == (n, 7, 4)
    with pytest.raises(KarlError):
        b.update(zp[:3], zq)
    with pytest.raises(KarlError):
        b.reset(np.ones(3, bool), np.eye(4))
    with pytest.raises(KarlError):
        BatchedPoseEKF(0, CFG)


def _innovation_inverse(S: np.ndarray, r: float = 0.0):
    """S⁻¹ and log det S from the update kernel, with the rotational block set to ``S − r I``."""
    n = len(S)
    Pa = np.zeros((n, 6, 6))
    Pa[:, :3, :3] = S - r * np.eye(3)
    z3, q = np.zeros((n, 3)), np.tile([1.0, 0, 0, 0], (n, 1))
    out = innovation_rows(z3, q, np.ones((n, 3)), Pa, z3, q, np.ones(n, bool), np.ones(n), np.full(n, r))
    return out[2], out[6]


def test_innovation_inverse_matches_numpy_and_flags_non_pd():
    rng = np.random.default_rng(2)
    A = rng.normal(size=(100, 3, 3))
    S = A @ A.transpose(0, 2, 1) + 0.1 * np.eye(3)
    Si, ld = _innovation_inverse(S, r=0.05)
    np.testing.assert_allclose(Si, np.linalg.inv(S), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(ld, np.linalg.slogdet(S)[1], atol=1e-10)
    Si, ld = _innovation_inverse(np.diag([1.0, -1.0, 1.0])[None])
    assert np.isnan(Si).any() and np.isnan(ld).all()


def test_imm_single_facade_equals_batched_rows():
    cfg = dataclasses.replace(CFG, adaptive=dataclasses.replace(CFG.adaptive, enabled=True))
    f = make_pose_filter(cfg)
    assert isinstance(f, AdaptivePoseEKF)
    assert isinstance(make_pose_filter(CFG), PoseEKF) == (not CFG.adaptive.enabled)
    rng = np.random.default_rng(3)
    n = 3
    tr = speed_change_tracks(n, 0.03, 0.15, 2.0, 4.0, DT, rng)
    zp, zq = noisy_measurements(tr, 0.005, np.radians(2), rng)
    b = BatchedPoseEKF(n, cfg)
    singles = [AdaptivePoseEKF(cfg) for _ in range(n)]
    b.update(zp[:, 0], zq[:, 0])
    for i, s in enumerate(singles):
        s.update_pq(zp[i, 0], zq[i, 0])
    for k in range(1, tr.t.size):
        b.predict(DT)
        lost = 25 <= k < 30
        b.update(None if lost else zp[:, k], None if lost else zq[:, k])
        for i, s in enumerate(singles):
            s.predict(DT)
            s.update_pq(None if lost else zp[i, k], None if lost else zq[i, k])
    for i, s in enumerate(singles):
        np.testing.assert_allclose(s.p_world_obj, b.p[i], atol=1e-12)
        np.testing.assert_allclose(s.P, b.P[i], rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(s.mode_probs, b.mode_probs[i], atol=1e-12)


def _rot(q):
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(np.roll(q, -1))  # scipy's order is (x, y, z, w)


def _boxminus(a, b):
    """Full 12-d error-state difference [δp, δθ, δv, δω] of nominal states a ⊟ b (13,)."""
    return np.concatenate([a[:3] - b[:3], (_rot(a[3:7]) * _rot(b[3:7]).inv()).as_rotvec(), a[7:] - b[7:]])


def _boxplus(x, d):
    from scipy.spatial.transform import Rotation

    q = np.roll((Rotation.from_rotvec(d[3:6]) * _rot(x[3:7])).as_quat(), 1)
    return np.concatenate([x[:3] + d[:3], q if q[0] >= 0 else -q, x[7:10] + d[6:9], x[10:] + d[9:]])


def test_imm_matches_a_textbook_imm_of_two_single_filters():
    """The IMM against a reference written here: two fixed-Q :class:`PoseEKF` (smooth and manoeuvre
    densities; that filter is cross-checked against filterpy) mixed, weighed and combined with full 12×12
    covariances and scipy rotations.  The implementation's block-diagonal, isotropic moment matching
    is an approximation, so the two agree to a tolerance far below the tracking error, not exactly."""
    cfg = dataclasses.replace(CFG, adaptive=dataclasses.replace(CFG.adaptive, enabled=True))
    ad = cfg.adaptive
    fixed = dataclasses.replace(cfg, adaptive=dataclasses.replace(ad, enabled=False))
    manoeuvre = dataclasses.replace(fixed, noise=dataclasses.replace(
        CFG.noise, accel_density=ad.manoeuvre_accel_density, ang_accel_density=ad.manoeuvre_ang_accel_density))
    rng = np.random.default_rng(3)
    tr = speed_change_tracks(1, 0.03, 0.15, 2.0, 4.0, DT, rng)
    zp, zq = noisy_measurements(tr, 0.005, np.radians(2), rng)
    imm = AdaptivePoseEKF(cfg)
    models = [PoseEKF(fixed), PoseEKF(manoeuvre)]
    for m in models:
        m._gate = np.inf  # the IMM corrects every model once any model accepts the pose
        m.update_pq(zp[0, 0], zq[0, 0])
    imm.update_pq(zp[0, 0], zq[0, 0])
    mu = np.array([ad.initial_smooth_prob, 1 - ad.initial_smooth_prob])
    a, b = np.exp(-DT / ad.smooth_sojourn_s), np.exp(-DT / ad.manoeuvre_sojourn_s)
    Pi = np.array([[a, 1 - a], [1 - b, b]])
    dp, dmu, track_err, mu_man = [], [], [], []
    for k in range(1, tr.t.size):
        c = mu @ Pi  # mixing: c_j = Σ_i Π_ij μ_i, μ_i|j = Π_ij μ_i / c_j
        xs, Ps = [m.x.copy() for m in models], [m.P.copy() for m in models]
        for j, m in enumerate(models):
            w = Pi[:, j] * mu / c[j]
            d = [_boxminus(xs[i], xs[j]) for i in range(2)]
            dbar = w[0] * d[0] + w[1] * d[1]
            P0 = sum(w[i] * (Ps[i] + np.outer(d[i] - dbar, d[i] - dbar)) for i in range(2))
            m.x, m.P = _boxplus(xs[j], dbar), 0.5 * (P0 + P0.T)
        loglik = []
        for m in models:
            m.predict(DT)
            assert m.update_pq(zp[0, k], zq[0, k])
            loglik.append(-0.5 * (m.y @ np.linalg.solve(m.S, m.y) + np.linalg.slogdet(m.S)[1]))
        mu = c * np.exp(np.array(loglik) - max(loglik))
        mu /= mu.sum()
        d = [_boxminus(m.x, models[0].x) for m in models]
        x = _boxplus(models[0].x, mu[0] * d[0] + mu[1] * d[1])
        imm.predict(DT)
        assert imm.update_pq(zp[0, k], zq[0, k])
        dp.append(np.linalg.norm(imm.p_world_obj - x[:3]))
        dmu.append(abs(imm.mode_probs[1] - mu[1]))
        track_err.append(np.linalg.norm(x[:3] - tr.p_world_obj[0, k]))
        mu_man.append(mu[1])
    assert max(dp) < 2e-3 and max(dp) < 0.2 * max(track_err)
    assert max(dmu) < 0.05
    assert max(mu_man) > 0.9 and mu_man[10] < 0.1  # the reference itself switches: the check has teeth


def test_imm_switches_to_the_manoeuvre_model_and_back():
    cfg = dataclasses.replace(CFG, adaptive=dataclasses.replace(CFG.adaptive, enabled=True))
    rng = np.random.default_rng(4)
    n = 64
    tr = speed_change_tracks(n, 0.03, 0.15, 3.0, 6.0, DT, rng)
    zp, zq = noisy_measurements(tr, 0.005, np.radians(2), rng)
    b = BatchedPoseEKF(n, cfg)
    b.update(zp[:, 0], zq[:, 0])
    mu = []
    for k in range(1, tr.t.size):
        b.predict(DT)
        b.update(zp[:, k], zq[:, k])
        mu.append(b.mode_probs[:, 1].mean())
    mu = np.array(mu)
    k_change = 30
    assert mu[k_change - 5 : k_change - 1].mean() < 0.2  # steady: smooth model
    assert mu[k_change : k_change + 4].max() > 0.6  # the manoeuvre is picked up within a few steps
    assert mu[-5:].mean() < 0.3  # and released afterwards
    assert (b.status == STATUS_ACCEPTED).mean() > 0.9
    np.testing.assert_allclose(b.mode_probs.sum(1), 1.0)
