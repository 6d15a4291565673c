"""``karl bench ekf``: latency, blackout accuracy, recovery and consistency of the pose filter.

:func:`bench_ekf` runs everything on synthetic tracks (:mod:`karl.estimation.scenarios`) and returns a
JSON-able dict; the CLI prints it.  Protocol (issue "The Kalman-filter layer", targets):

* measurements at 10 Hz with σ 5 mm / 2° (per axis), 3 s of observations, a 1 s blackout (10
  control steps without a pose), then 2 s of observations again;
* motions ``linear_5cm_s``, ``linear_15cm_s``, ``random`` (0–5 cm/s, turning path, rotations up to
  14.5°/s per axis) and ``speed_change`` (3 → 15 cm/s in a new direction 1 s before the blackout);
* variants: fixed-Q EKF and the two-model IMM, each with the ``predict_only`` and the paper's
  ``last_observation`` loss mode;
* errors at the end of the blackout over the trials (mean, 95th percentile, max); the targets are
  checked on the 95th percentile;
* recovery: whether the first pose after the blackout passes the gate, steps until the position
  error is below 1 cm, and whether the true object lies in the frustum of the recovery view target
  computed from 64 belief samples (camera 25 cm above the last seen position, looking down,
  70° × 55° FoV) versus in the unchanged camera view;
* consistency: NEES of the 12-D error on tracks drawn from the filter's own model;
* speed: single predict+update (µs) and batched predict+update for 1024 envs (ms/step); wall-clock
  medians and the minimum CPU time per call over repeats (robust to other load on the machine).
"""

from __future__ import annotations

import dataclasses
import math
import os
import platform
import time

import numpy as np
from scipy.stats import chi2

from karl.estimation.batched import BatchedPoseEKF
from karl.estimation.config import EKFConfig, load_ekf_config
from karl.estimation.ekf import PoseEKF
from karl.estimation.filters import AdaptivePoseEKF
from karl.estimation.recovery import in_view_mask, view_target
from karl.estimation.scenarios import (
    linear_tracks,
    model_tracks,
    nees,
    noisy_measurements,
    random_tracks,
    run_blackout,
    speed_change_tracks,
)
from karl.geometry import random_quat

#: Targets of the issue (m, rad, µs, ms).
TARGETS = {
    "linear_5cm_s_pos_p95_m": 0.02,
    "linear_15cm_s_pos_p95_m": 0.04,
    "random_pos_p95_m": 0.03,
    "random_rot_p95_rad": math.radians(10.0),
    "nees_in_band_frac": 0.90,
    "single_predict_update_us": 50.0,
    "batched_1024_predict_update_ms": 2.0,
}

DT = 0.1  # s, 10 Hz
OBS_STEPS = 30  # 3 s of observations before the blackout
BLACKOUT_STEPS = 10  # 1 s
AFTER_STEPS = 20  # 2 s after
SIGMA_P = 0.005  # m
SIGMA_R = math.radians(2.0)  # rad
FOV_H, FOV_V = math.radians(70.0), math.radians(55.0)  # L515-like depth FoV (reference facts §1)
NEAR, FAR = 0.07, 2.0  # m
CAM_HEIGHT = 0.25  # m above the last seen position


def variant_config(base: EKFConfig, adaptive: bool, mode: str) -> EKFConfig:
    """``base`` with the adaptive switch and loss mode replaced."""
    return dataclasses.replace(
        base,
        adaptive=dataclasses.replace(base.adaptive, enabled=adaptive),
        loss=dataclasses.replace(base.loss, mode=mode),
    )


def scenario_tracks(name: str, n: int, rng: np.random.Generator):
    """The bench's tracks for motion ``name`` (n trials, long enough for observe + blackout + after)."""
    duration = (OBS_STEPS + BLACKOUT_STEPS + AFTER_STEPS) * DT
    if name == "linear_5cm_s":
        return linear_tracks(n, 0.05, duration, DT, rng)
    if name == "linear_15cm_s":
        return linear_tracks(n, 0.15, duration, DT, rng)
    if name == "random":
        return random_tracks(n, duration, DT, rng)
    if name == "speed_change":
        return speed_change_tracks(n, 0.03, 0.15, (OBS_STEPS - 10) * DT, duration, DT, rng)
    raise ValueError(name)


SCENARIOS = ("linear_5cm_s", "linear_15cm_s", "random", "speed_change")


def _stats(a: np.ndarray, scale: float = 1.0) -> dict[str, float]:
    a = np.asarray(a, dtype=float) * scale
    return {"mean": float(a.mean()), "p95": float(np.percentile(a, 95)), "max": float(a.max())}


def _view_hits(res, tracks, n_view: int) -> dict[str, float]:
    """Recovery view target from the belief samples at the blackout's end vs the unchanged view."""
    k_end = OBS_STEPS + BLACKOUT_STEPS
    R_down = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # OpenCV camera looking down
    hit_t = hit_c = 0
    frac = []
    for i in range(n_view):
        last_seen = tracks.p_world_obj[i, OBS_STEPS]
        T = np.eye(4)
        T[:3, :3] = R_down
        T[:3, 3] = last_seen + np.array([0.0, 0.0, CAM_HEIGHT])
        vt = view_target(res.p_samples_end[i], T, FOV_H, FOV_V, NEAR, FAR)
        truth = tracks.p_world_obj[i, k_end][None]
        R_t = vt.T_world_cam_target[:3, :3]
        hit_t += bool(in_view_mask(truth, R_t, T[:3, 3], FOV_H, FOV_V, NEAR, FAR)[0])
        hit_c += bool(in_view_mask(truth, R_down, T[:3, 3], FOV_H, FOV_V, NEAR, FAR)[0])
        frac.append(vt.frac_in_view)
    return {
        "true_pose_in_target_view": hit_t / n_view,
        "true_pose_in_unchanged_view": hit_c / n_view,
        "expected_frac_in_target_view": float(np.mean(frac)),
    }


def blackout_study(base: EKFConfig, seed: int, n_trials: int = 400, n_view: int = 150) -> dict:
    """Blackout errors and recovery for every variant × loss mode × motion (same tracks and noise)."""
    out: dict = {}
    for adaptive in (False, True):
        for mode in ("predict_only", "last_observation"):
            cfg = variant_config(base, adaptive, mode)
            key = f"{'imm' if adaptive else 'fixed'}/{mode}"
            out[key] = {}
            for si, name in enumerate(SCENARIOS):
                rng = np.random.default_rng([seed, si])
                tracks = scenario_tracks(name, n_trials, rng)
                res = run_blackout(cfg, tracks, OBS_STEPS, BLACKOUT_STEPS, rng, SIGMA_P, SIGMA_R)
                rec = res.recover_steps
                out[key][name] = {
                    "pos_err_end_m": _stats(res.pos_err_end),
                    "rot_err_end_deg": _stats(res.rot_err_end, 180.0 / math.pi),
                    "pos_sigma3_end_m_mean": float(res.pos_sigma3_end.mean()),
                    "first_pose_accepted_frac": float(res.first_accepted.mean()),
                    "recover_below_1cm_steps_median": float(np.median(rec)),
                    "recovered_within_2s_frac": float(np.isfinite(rec).mean()),
                    "pos_err_after_mean_m": float(res.pos_err_after.mean()),
                    "view": _view_hits(res, tracks, min(n_view, n_trials)),
                }
    return out


def consistency_study(base: EKFConfig, seed: int, n: int = 200, steps: int = 100) -> dict:
    """NEES on tracks drawn from the smooth model's own noise (matching Q and R)."""
    lo, hi = chi2.ppf(0.025, 12), chi2.ppf(0.975, 12)
    out = {"band_95": [float(lo), float(hi)], "dof": 12}
    for adaptive in (False, True):
        cfg = variant_config(base, adaptive, "predict_only")
        rng = np.random.default_rng([seed, 99])
        tr, p_mean0, q_mean0 = model_tracks(n, steps, DT, cfg, rng)
        zp, zq = noisy_measurements(tr, cfg.noise.meas_pos_sigma, cfg.noise.meas_rot_sigma_rad, rng)
        ekf = BatchedPoseEKF(n, cfg)
        ekf.reset(None, p_world_obj=p_mean0, q_world_obj=q_mean0)  # the truth's prior: mean, P0
        vals = []
        for k in range(1, steps + 1):
            ekf.predict(DT)
            ekf.update(zp[:, k], zq[:, k])
            truth = (tr.p_world_obj[:, k], tr.q_world_obj[:, k], tr.v_world[:, k], tr.w_world[:, k])
            vals.append(nees(ekf, *truth))
        v = np.stack(vals, 1)
        out["imm" if adaptive else "fixed"] = {
            "in_band_frac": float(((v >= lo) & (v <= hi)).mean()),
            "mean_nees": float(v.mean()),
        }
    return out


def _time_calls(fn, n_calls: int, repeats: int) -> dict[str, float]:
    """Wall-clock median and minimum CPU time per call (s) over ``repeats`` batches of ``n_calls``."""
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(n_calls):
            fn()
        wall.append((time.perf_counter() - t0) / n_calls)
        cpu.append((time.process_time() - c0) / n_calls)
    return {
        "wall_median": float(np.median(wall)),
        "wall_min": float(np.min(wall)),
        "cpu_min": float(np.min(cpu)),
    }


def speed_study(base: EKFConfig, seed: int, n_env: int = 1024) -> dict:
    """Latency of predict+update: single filter (µs) and batched (ms/step), fixed and IMM."""
    rng = np.random.default_rng([seed, 7])
    out = {}
    cfg = variant_config(base, False, "predict_only")
    p0 = np.array([0.5, 0.0, 0.2])
    q0 = random_quat(rng)
    zp = p0 + rng.normal(0.0, SIGMA_P, (256, 3))
    ekf = PoseEKF(cfg)
    ekf.reset(p_world_obj=p0, q_world_obj=q0, w_world=[0.1, -0.2, 0.05])
    it = iter(range(10**12))

    def single():
        ekf.predict(DT)
        ekf.update_pq(zp[next(it) % 256], q0)

    for _ in range(200):
        single()
    t = _time_calls(single, 2000, 7)
    out["single_fixed_predict_update_us"] = {k: v * 1e6 for k, v in t.items()}
    aekf = AdaptivePoseEKF(cfg)
    aekf.reset(p_world_obj=p0, q_world_obj=q0)

    def single_imm():
        aekf.predict(DT)
        aekf.update_pq(zp[next(it) % 256], q0)

    t = _time_calls(single_imm, 200, 5)
    out["single_imm_predict_update_us"] = {k: v * 1e6 for k, v in t.items()}
    for adaptive in (False, True):
        b = BatchedPoseEKF(n_env, cfg, adaptive=adaptive)
        P = rng.normal(0.0, 0.2, (n_env, 3))
        Q = random_quat(rng, n_env)
        b.update(P, Q)
        zs = [P + rng.normal(0.0, SIGMA_P, (n_env, 3)) for _ in range(16)]
        valid = rng.random((16, n_env)) > 0.1  # 10 % dropouts

        def batched():
            k = next(it) % 16
            b.predict(DT)
            b.update(zs[k], Q, valid[k])

        for _ in range(5):
            batched()
        t = _time_calls(batched, 20, 7)
        key = f"batched_{'imm' if adaptive else 'fixed'}_{n_env}_predict_update_ms"
        out[key] = {k: v * 1e3 for k, v in t.items()}
    return out


def bench_ekf(seed: int = 0) -> dict:
    """Measure the pose filter against the issue's targets; returns a JSON-able dict.

    Keys: ``machine``, ``config`` (the built-in ``ekf.toml`` values used), ``speed``,
    ``blackout`` (per variant ``fixed|imm`` / loss mode / motion), ``consistency``, ``targets``
    (value, limit, pass; fixed filter, configured loss mode) and ``loss_mode`` (configured default,
    which mode measured better and the evidence).
    """
    base = load_ekf_config()
    t0 = time.perf_counter()
    speed = speed_study(base, seed)
    blackout = blackout_study(base, seed)
    consistency = consistency_study(base, seed)

    default_key = f"{'imm' if base.adaptive.enabled else 'fixed'}/{base.loss.mode}"
    d = blackout[default_key]
    sp = speed
    fixed_key = "fixed"
    values = {
        "linear_5cm_s_pos_p95_m": d["linear_5cm_s"]["pos_err_end_m"]["p95"],
        "linear_15cm_s_pos_p95_m": d["linear_15cm_s"]["pos_err_end_m"]["p95"],
        "random_pos_p95_m": d["random"]["pos_err_end_m"]["p95"],
        "random_rot_p95_rad": math.radians(d["random"]["rot_err_end_deg"]["p95"]),
        "nees_in_band_frac": consistency[fixed_key]["in_band_frac"],
        "single_predict_update_us": sp["single_fixed_predict_update_us"]["cpu_min"],
        "batched_1024_predict_update_ms": sp["batched_fixed_1024_predict_update_ms"]["cpu_min"],
    }
    targets = {
        k: {"value": float(v), "limit": TARGETS[k], "pass": bool(v >= TARGETS[k]) if k == "nees_in_band_frac"
            else bool(v <= TARGETS[k])}
        for k, v in values.items()
    }

    # which loss mode recovers better: lower p95 error at the blackout's end on more motions,
    # ties broken by the mean error after the blackout
    variant = "imm" if base.adaptive.enabled else "fixed"
    po, lo = blackout[f"{variant}/predict_only"], blackout[f"{variant}/last_observation"]
    wins_po = sum(po[s]["pos_err_end_m"]["p95"] < lo[s]["pos_err_end_m"]["p95"] for s in SCENARIOS)
    after_po = float(np.mean([po[s]["pos_err_after_mean_m"] for s in SCENARIOS]))
    after_lo = float(np.mean([lo[s]["pos_err_after_mean_m"] for s in SCENARIOS]))
    po_better = (wins_po, -after_po) > (len(SCENARIOS) - wins_po, -after_lo)
    better = "predict_only" if po_better else "last_observation"
    return {
        "seed": seed,
        "machine": {
            "python": platform.python_version(),
            "numpy": np.__version__,
            "cpu_count": os.cpu_count(),
            "load_avg_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        },
        "config": dataclasses.asdict(base),
        "protocol": {
            "dt_s": DT, "obs_steps": OBS_STEPS, "blackout_steps": BLACKOUT_STEPS, "after_steps": AFTER_STEPS,
            "meas_sigma_m": SIGMA_P, "meas_sigma_deg": math.degrees(SIGMA_R), "trials_per_motion": 400,
        },
        "speed": speed,
        "blackout": blackout,
        "consistency": consistency,
        "targets": targets,
        "loss_mode": {
            "configured": base.loss.mode,
            "measured_better": better,
            "predict_only_wins_p95": int(wins_po),
            "of_motions": len(SCENARIOS),
            "mean_pos_err_after_blackout_m": {"predict_only": after_po, "last_observation": after_lo},
        },
        "elapsed_s": time.perf_counter() - t0,
    }
