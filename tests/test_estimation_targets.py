"""The issue's targets: blackout accuracy, loss-mode choice, adaptivity, consistency, speed."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.stats import chi2

from karl.bench.ekf import (
    BLACKOUT_STEPS,
    DT,
    OBS_STEPS,
    SCENARIOS,
    SIGMA_P,
    SIGMA_R,
    scenario_tracks,
    variant_config,
)
from karl.estimation import BatchedPoseEKF, load_ekf_config
from karl.estimation.scenarios import model_tracks, nees, noisy_measurements, run_blackout

BASE = load_ekf_config()
N_TRIALS = 300


def _blackout(name, adaptive=False, mode="predict_only", seed=0, n=N_TRIALS):
    rng = np.random.default_rng([seed, SCENARIOS.index(name)])
    tracks = scenario_tracks(name, n, rng)
    cfg = variant_config(BASE, adaptive, mode)
    return run_blackout(cfg, tracks, OBS_STEPS, BLACKOUT_STEPS, rng, SIGMA_P, SIGMA_R)


@pytest.mark.parametrize(
    "name, pos_limit, rot_limit_deg",
    [("linear_5cm_s", 0.02, None), ("linear_15cm_s", 0.04, None), ("random", 0.03, 10.0)],
)
def test_blackout_errors_meet_targets(name, pos_limit, rot_limit_deg):
    """3 s at 10 Hz (σ 5 mm / 2°), then 1 s without poses: 95th-percentile error at the end."""
    r = _blackout(name, BASE.adaptive.enabled, BASE.loss.mode)
    assert np.percentile(r.pos_err_end, 95) <= pos_limit
    if rot_limit_deg is not None:
        assert math.degrees(np.percentile(r.rot_err_end, 95)) <= rot_limit_deg
    assert r.first_accepted.mean() > 0.95  # the returning pose passes the gate


def test_default_loss_mode_is_the_better_one():
    assert BASE.loss.mode == "predict_only"
    for name in ("linear_5cm_s", "random"):
        po = _blackout(name, mode="predict_only", n=150)
        lo = _blackout(name, mode="last_observation", n=150)
        assert np.percentile(po.pos_err_end, 95) < np.percentile(lo.pos_err_end, 95)
        assert po.pos_err_after.mean() < lo.pos_err_after.mean()
        assert po.first_accepted.mean() > lo.first_accepted.mean()


def test_imm_follows_a_speed_change_better_and_matches_on_steady_motion():
    fixed = _blackout("speed_change", adaptive=False)
    imm = _blackout("speed_change", adaptive=True)
    assert np.percentile(imm.pos_err_end, 95) < 0.85 * np.percentile(fixed.pos_err_end, 95)
    steady_f = _blackout("linear_5cm_s", adaptive=False, n=150)
    steady_i = _blackout("linear_5cm_s", adaptive=True, n=150)
    assert np.percentile(steady_i.pos_err_end, 95) < 1.25 * np.percentile(steady_f.pos_err_end, 95)


@pytest.mark.parametrize("adaptive", [False, True])
def test_nees_consistency(adaptive):
    """Noise matching the configuration: NEES (12 dof) inside the 95 % χ² band on ≥ 90 % of steps.

    The tracks follow the filter's own constant-velocity model (speeds up to about 0.6 m/s), so the
    coasting prior, which departs from that model on purpose after a gated pose, is switched off."""
    cfg = variant_config(BASE, adaptive, "predict_only")
    cfg = dataclasses.replace(cfg, loss=dataclasses.replace(cfg.loss, max_speed=math.inf, bound_to_workspace=False))
    rng = np.random.default_rng(11)
    n, steps = 100, 80
    tr, p0, q0 = model_tracks(n, steps, DT, cfg, rng)
    zp, zq = noisy_measurements(tr, cfg.noise.meas_pos_sigma, cfg.noise.meas_rot_sigma_rad, rng)
    ekf = BatchedPoseEKF(n, cfg)
    ekf.reset(None, p_world_obj=p0, q_world_obj=q0)
    vals = []
    for k in range(1, steps + 1):
        ekf.predict(DT)
        ekf.update(zp[:, k], zq[:, k])
        vals.append(nees(ekf, tr.p_world_obj[:, k], tr.q_world_obj[:, k], tr.v_world[:, k], tr.w_world[:, k]))
    v = np.stack(vals)
    lo, hi = chi2.ppf(0.025, 12), chi2.ppf(0.975, 12)
    assert ((v >= lo) & (v <= hi)).mean() >= 0.90
    if not adaptive:
        assert 10.5 < np.median(v.mean(0)) < 13.5  # mean NEES ≈ 12

# Speed targets (single ≤ 50 µs, batched 1024 ≤ 2 ms) are measured by `karl bench ekf`, not by timed tests.
