"""The coasting prior of ``[loss]``: while no fresh pose is fused, a speed above ``max_speed`` decays and
the mean stays inside the object's box (karl.estimation.model, docs/estimation.md)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from karl.errors import ConfigError
from karl.estimation import BatchedPoseEKF, PoseEKF, load_ekf_config
from karl.estimation.config import EKFConfig
from karl.geometry import random_quat

CFG = load_ekf_config()
DT = 0.1


def _without_prior(cfg: EKFConfig = CFG) -> EKFConfig:
    return dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, max_speed=math.inf, bound_to_workspace=False))


def test_builtin_config_has_the_prior_on():
    assert CFG.loss.max_speed == pytest.approx(0.15)
    assert CFG.loss.excess_speed_tau == pytest.approx(0.5)
    assert CFG.loss.bound_to_workspace
    assert CFG.loss.wall_turn_back == pytest.approx(0.5)


def test_a_spike_velocity_decays_to_the_sustained_speed_while_coasting():
    """Lost right after a 0.40 m/s spike: the excess over 0.15 m/s decays with τ = 0.5 s, the direction kept;
    without the prior the mean runs on at 0.40 m/s (1.2 m in 3 s)."""
    on, off = BatchedPoseEKF(1, CFG), BatchedPoseEKF(1, _without_prior())
    for f in (on, off):
        f.reset(None, p_world_obj=[[0.5, 0.0, 0.1]], q_world_obj=[[1.0, 0.0, 0.0, 0.0]], v_world=[[0.32, 0.24, 0.0]])
        for _ in range(30):  # 3 s without a pose
            f.predict(DT)
            f.update(None, None)
    # the first prediction follows the reset (a fresh pose), the next 29 coast
    speed = 0.15 + 0.25 * math.exp(-29 * DT / 0.5)
    np.testing.assert_allclose(on.v[0], speed * np.array([0.8, 0.6, 0.0]), rtol=1e-9)
    run_on = np.linalg.norm(on.p[0] - [0.5, 0.0, 0.1])
    assert run_on == pytest.approx(0.4 * DT + sum(
        (0.15 + 0.25 * math.exp(-k * DT / 0.5)) * DT for k in range(1, 30)), rel=1e-9)
    assert run_on < 0.62
    assert np.linalg.norm(off.p[0] - [0.5, 0.0, 0.1]) == pytest.approx(1.2, rel=1e-9)
    # the covariance is the unconstrained one: the belief is no more certain for the prior
    np.testing.assert_allclose(on.P, off.P, rtol=1e-12)


def _turn_back(r: float, cfg: EKFConfig = CFG) -> EKFConfig:
    return dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, wall_turn_back=r))


def test_the_coasting_mean_stays_in_the_box_and_stops_at_its_face():
    f = BatchedPoseEKF(2, _turn_back(0.0))
    f.reset(None, p_world_obj=[[0.70, 0.0, 0.05], [0.50, -0.30, 0.05]], q_world_obj=random_quat(np.random.default_rng(1), 2),
            v_world=[[0.10, 0.02, 0.0], [0.0, -0.12, 0.0]])
    f.set_bounds(None, [0.35, -0.35, 0.05], [0.75, 0.35, 0.45])
    for _ in range(20):
        f.predict(DT)
        f.update(None, None)
    assert f.p[0, 0] == pytest.approx(0.75) and f.v[0, 0] == 0.0
    assert f.v[0, 1] == pytest.approx(0.02) and f.p[0, 1] == pytest.approx(0.02 * 2.0)  # along the face: free
    assert f.p[1, 1] == pytest.approx(-0.35) and f.v[1, 1] == 0.0
    assert (f.p >= f.lower - 1e-12).all() and (f.p <= f.upper + 1e-12).all()


def _coast_to_wall(r: float, seconds: float = 2.0) -> BatchedPoseEKF:
    """An object tracked for 2 s from x = 0.50 m at +0.10 m/s (exact poses), then lost at 0.70 m; the box's face
    at x = 0.75 m: it reaches it 0.5 s into the loss."""
    f = BatchedPoseEKF(1, _turn_back(r))
    q = [[1.0, 0.0, 0.0, 0.0]]
    f.reset(None, p_world_obj=[[0.50, 0.0, 0.05]], q_world_obj=q, v_world=[[0.10, 0.0, 0.0]])
    f.set_bounds(None, [0.35, -0.35, 0.05], [0.75, 0.35, 0.45])
    for k in range(20):
        f.predict(DT)
        assert f.update([[0.50 + 0.10 * DT * (k + 1), 0.0, 0.05]], q).all()
    for _ in range(int(round(seconds / DT))):
        f.predict(DT)
        f.update(None, None)
    return f


def test_at_a_wall_the_belief_mixes_stopped_and_turned_back():
    """Stopped (r = 0): the mean waits on the face. Turned back (r = 1): the mirror image, 0.75 − 0.10 × 1.5 = 0.60 m
    after 2 s, as certain as the stopped belief. Both (r = 0.5): their mean, 0.675 m at −0.05 m/s, with the two
    hypotheses' spread: a velocity variance r (1 − r) (0.10 m/s)² at the face, so 1.5 s later the position variance
    is larger by about 0.25 × 0.01 × 1.5² m² on every axis."""
    stop, back, mix = _coast_to_wall(0.0), _coast_to_wall(1.0), _coast_to_wall(0.5)
    assert stop.p[0, 0] == pytest.approx(0.75) and stop.v[0, 0] == 0.0
    assert back.p[0, 0] == pytest.approx(0.60, abs=2e-3) and back.v[0, 0] == pytest.approx(-0.10, abs=2e-3)
    assert mix.p[0, 0] == pytest.approx(0.675, abs=2e-3) and mix.v[0, 0] == pytest.approx(-0.05, abs=1e-3)
    assert back.pos_sigma3[0] == pytest.approx(stop.pos_sigma3[0])
    added = (mix.pos_sigma3[0] / 3) ** 2 - (stop.pos_sigma3[0] / 3) ** 2
    assert added == pytest.approx(0.25 * 0.10**2 * 1.5**2, rel=0.1)
    assert mix.pos_sigma3[0] > 0.075  # both hypotheses (0.75 and 0.60 m) inside its 3σ
    for f in (stop, back, mix):  # along the face and in z nothing changes
        assert abs(f.p[0, 1]) < 1e-3 and f.p[0, 2] == pytest.approx(0.05, abs=1e-3)


def test_a_tracked_object_is_not_touched_by_the_prior():
    """Fresh poses every step of a 0.40 m/s conveyor outside the box: the same state as without the prior."""
    rng = np.random.default_rng(3)
    on, off = BatchedPoseEKF(4, CFG), BatchedPoseEKF(4, _without_prior())
    p, q = rng.normal(0.5, 0.05, (4, 3)), random_quat(rng, 4)
    v = np.array([[0.4, 0.0, 0.0]] * 4)
    for f in (on, off):
        f.reset(None, p_world_obj=p, q_world_obj=q, v_world=v)
    on.set_bounds(None, [0.0, -0.1, 0.0], [0.3, 0.1, 0.2])
    for k in range(40):
        zp = p + v * DT * (k + 1) + rng.normal(0, 0.002, (4, 3))
        for f in (on, off):
            f.predict(DT)
            assert f.update(zp, q).all()
    np.testing.assert_allclose(on.p, off.p, atol=0.0)
    np.testing.assert_allclose(on.v, off.v, atol=0.0)


def test_single_filter_equals_batched_with_the_prior_and_a_box():
    rng = np.random.default_rng(7)
    n = 6
    cfg = _turn_back(0.5)
    b = BatchedPoseEKF(n, cfg, adaptive=False)
    singles = [PoseEKF(cfg) for _ in range(n)]
    p, q = rng.normal(0.5, 0.1, (n, 3)), random_quat(rng, n)
    v = rng.normal(0.0, 0.25, (n, 3))
    lo, hi = np.array([0.35, -0.35, 0.0]), np.array([0.75, 0.35, 0.4])
    b.reset(None, p_world_obj=p, q_world_obj=q, v_world=v)
    b.set_bounds(None, lo, hi)
    for i, s in enumerate(singles):
        s.reset(p_world_obj=p[i], q_world_obj=q[i], v_world=v[i])
        s.set_bounds(lo, hi)
    for k in range(60):
        p = p + v * DT
        zp = p + rng.normal(0, 0.005, (n, 3))
        valid = ((k // 10) % 2 == 0) & (rng.random(n) > 0.2)  # 1 s losses, dropouts
        b.predict(DT)
        b.update(zp, q, valid)
        for i, s in enumerate(singles):
            s.predict(DT)
            s.update_pq(zp[i] if valid[i] else None, q[i] if valid[i] else None)
    for i, s in enumerate(singles):
        np.testing.assert_allclose(b.p[i], s.x[0:3], atol=1e-12)
        np.testing.assert_allclose(b.v[i], s.x[7:10], atol=1e-12)
        assert b.pos_sigma3[i] == pytest.approx(s.pos_sigma3, rel=1e-9)
    assert (b.p <= hi + 1e-12).all() and (b.p >= lo - 1e-12).all()


def test_bad_prior_settings_and_boxes_are_refused(tmp_path):
    from karl.config.schema import builtin_path

    text = builtin_path("ekf").read_text()
    bad = tmp_path / "ekf.toml"
    bad.write_text(text.replace("max_speed = 0.15", "max_speed = 0.0"))
    with pytest.raises(ConfigError, match="max_speed"):
        load_ekf_config(bad)
    bad.write_text(text.replace("max_speed = 0.15", "max_speed = 0.15\nwall_turn_back = 1.5")
                   .replace("\nwall_turn_back = 0.5", ""))
    with pytest.raises(ConfigError, match="wall_turn_back"):
        load_ekf_config(bad)
    f = BatchedPoseEKF(1, CFG)
    with pytest.raises(Exception, match="lower <= upper"):
        f.set_bounds(None, [1.0, 0.0, 0.0], [0.0, 1.0, 1.0])


def test_the_env_keeps_each_slot_in_its_motion_box():
    from karl.task.config import load_env_config
    from karl.task.multi import make_env

    env = make_env(6, load_env_config().replace(object="builtin", workspace="W_KARL"), seed=0)
    assert len(set(env.motion.lower_env[:, 2].tolist())) > 1  # objects of several rest heights
    try:
        for _ in range(3):
            env.step(np.zeros((6, 7)))
        np.testing.assert_array_equal(env.ekf.lower, env.motion.lower_env)
        np.testing.assert_array_equal(env.ekf.upper, env.motion.upper_env)
        assert np.isfinite(env.ekf.lower).all()
    finally:
        env.close()
