"""Synthetic object tracks and blackout trials for the estimation tests and ``karl bench ekf``.

Motions follow the paper's evaluation classes (reference facts §6), sampled at the control rate:

* ``linear``: constant velocity of a given speed in a uniformly random 3-D direction, no rotation.
* ``random``: speed U(0, 5 cm/s) whose direction turns about a random axis at U(0, 20)°/s (a
  circular-arc path), and a constant world angular velocity with each component
  U(−14.5, 14.5)°/s ("random rotations of 0°–14.5° about x, y, z").
* ``speed_change``: linear at one speed, then, at a given time, a new velocity of another speed and
  random direction (the manoeuvre a fixed-Q filter follows slowly).
* ``model``: drawn from the filter's own process model with its configured Q (for NEES tests).

Measurements: ``p_meas = p + N(0, σ_p² I)``, ``q_meas = exp(N(0, σ_θ² I)) ⊗ q`` (world-frame
rotation noise), exactly the filter's measurement model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from karl.estimation.batched import BatchedPoseEKF
from karl.estimation.config import EKFConfig
from karl.estimation.model import process_noise
from karl.geometry import quat_conj, quat_mul, quat_to_rotvec, random_quat, rotvec_to_quat

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Tracks:
    """Ground truth for N tracks of T samples: times ``t`` (T,) s and per-track arrays."""

    t: FloatArray
    """(T,) s."""
    p_world_obj: FloatArray
    """(N, T, 3) m."""
    q_world_obj: FloatArray
    """(N, T, 4) wxyz."""
    v_world: FloatArray
    """(N, T, 3) m/s."""
    w_world: FloatArray
    """(N, T, 3) rad/s."""


def _unit(rng: np.random.Generator, n: int) -> FloatArray:
    u = rng.standard_normal((n, 3))
    return u / np.linalg.norm(u, axis=-1, keepdims=True)


def _start(rng: np.random.Generator, n: int) -> tuple[FloatArray, FloatArray]:
    p0 = np.array([0.5, 0.0, 0.2]) + rng.uniform(-0.2, 0.2, (n, 3))
    return p0, random_quat(rng, n)


def _rotate_const(q0: FloatArray, w: FloatArray, t: FloatArray) -> FloatArray:
    """``q(t) = exp(w t) ⊗ q0``: (N, 4), (N, 3), (T,) -> (N, T, 4)."""
    return quat_mul(rotvec_to_quat(w[:, None, :] * t[None, :, None]), q0[:, None, :])


def linear_tracks(n: int, speed: float, duration: float, dt: float, rng: np.random.Generator) -> Tracks:
    """Constant velocity ``speed`` m/s in random directions, no rotation, for ``duration`` s."""
    t = np.arange(int(round(duration / dt)) + 1) * dt
    p0, q0 = _start(rng, n)
    v = speed * _unit(rng, n)
    p = p0[:, None, :] + v[:, None, :] * t[None, :, None]
    q = np.broadcast_to(q0[:, None, :], (n, t.size, 4)).copy()
    V = np.broadcast_to(v[:, None, :], p.shape).copy()
    return Tracks(t, p, q, V, np.zeros_like(p))


def random_tracks(
    n: int,
    duration: float,
    dt: float,
    rng: np.random.Generator,
    max_speed: float = 0.05,
    max_turn_rate_deg: float = 20.0,
    max_ang_rate_deg: float = 14.5,
) -> Tracks:
    """The ``random`` motion class (module docstring); speeds m/s, rates deg/s."""
    t = np.arange(int(round(duration / dt)) + 1) * dt
    p0, q0 = _start(rng, n)
    v0 = rng.uniform(0.0, max_speed, n)[:, None] * _unit(rng, n)
    a = _unit(rng, n)  # turn axis
    Om = np.radians(rng.uniform(0.0, max_turn_rate_deg, n))  # turn rate, rad/s
    w = np.radians(rng.uniform(-max_ang_rate_deg, max_ang_rate_deg, (n, 3)))
    # v(t) = Rot(a, Ω t) v0;  p(t) = p0 + ∫ v = p0 + [t I + (1 − cos Ωt)/Ω [a]× + (t − sin Ωt/Ω) [a]×²] v0
    ph = Om[:, None] * t[None, :]  # (N, T)
    Omc = np.where(Om > 1e-9, Om, 1.0)[:, None]
    c1 = np.where(Om[:, None] > 1e-9, (1.0 - np.cos(ph)) / Omc, 0.5 * Om[:, None] * t**2)
    c2 = np.where(Om[:, None] > 1e-9, t - np.sin(ph) / Omc, Om[:, None] ** 2 * t**3 / 6.0)
    axv = np.cross(a, v0)  # [a]× v0
    aaxv = np.cross(a, axv)  # [a]×² v0
    p = (p0[:, None, :] + t[None, :, None] * v0[:, None, :]
         + c1[..., None] * axv[:, None] + c2[..., None] * aaxv[:, None])
    V = v0[:, None, :] + np.sin(ph)[..., None] * axv[:, None] + (1.0 - np.cos(ph))[..., None] * aaxv[:, None]
    q = _rotate_const(q0, w, t)
    return Tracks(t, p, q, V, np.broadcast_to(w[:, None, :], p.shape).copy())


def speed_change_tracks(
    n: int, speed0: float, speed1: float, t_change: float, duration: float, dt: float,
    rng: np.random.Generator,
) -> Tracks:
    """Linear at ``speed0`` m/s, then from ``t_change`` s at ``speed1`` m/s in a new random direction."""
    t = np.arange(int(round(duration / dt)) + 1) * dt
    p0, q0 = _start(rng, n)
    va = speed0 * _unit(rng, n)
    vb = speed1 * _unit(rng, n)
    before = (t <= t_change)[None, :, None]
    ta = np.minimum(t, t_change)[None, :, None]
    tb = np.maximum(t - t_change, 0.0)[None, :, None]
    p = p0[:, None, :] + va[:, None, :] * ta + vb[:, None, :] * tb
    V = np.where(before, va[:, None, :], vb[:, None, :])
    q = np.broadcast_to(q0[:, None, :], (n, t.size, 4)).copy()
    return Tracks(t, p, q, V, np.zeros_like(p))


def model_tracks(
    n: int, steps: int, dt: float, cfg: EKFConfig, rng: np.random.Generator
) -> tuple[Tracks, FloatArray, FloatArray]:
    """Tracks drawn from the filter's own model, for consistency (NEES) tests.

    The truth starts at ``(p̄0, q̄0, 0, 0) ⊞ e0`` with ``e0 ~ N(0, P0)`` and evolves as
    ``x ← f(x) ⊞ w``, ``w ~ N(0, Q)`` (the smooth model's Q).  Returns ``(tracks, p̄0 (N, 3),
    q̄0 (N, 4))``: a filter reset at ``(p̄0, q̄0)`` with ``P0`` is then consistent from the start.
    """
    from karl.estimation.model import initial_covariance

    Q = process_noise(dt, cfg.noise)
    LQ = np.linalg.cholesky(Q + 1e-30 * np.eye(12))
    L0 = np.linalg.cholesky(initial_covariance(cfg.init))
    p_mean, q_mean = _start(rng, n)
    e0 = rng.standard_normal((n, 12)) @ L0.T
    p = p_mean + e0[:, 0:3]
    q = quat_mul(rotvec_to_quat(e0[:, 3:6]), q_mean)
    v, w = e0[:, 6:9], e0[:, 9:12]
    P_ = np.empty((n, steps + 1, 3))
    Q_ = np.empty((n, steps + 1, 4))
    V_ = np.empty((n, steps + 1, 3))
    W_ = np.empty((n, steps + 1, 3))
    P_[:, 0], Q_[:, 0], V_[:, 0], W_[:, 0] = p, q, v, w
    for k in range(steps):
        e = rng.standard_normal((n, 12)) @ LQ.T
        p = p + v * dt + e[:, 0:3]
        q = quat_mul(rotvec_to_quat(e[:, 3:6]), quat_mul(rotvec_to_quat(w * dt), q))
        q = q / np.linalg.norm(q, axis=-1, keepdims=True)
        v = v + e[:, 6:9]
        w = w + e[:, 9:12]
        P_[:, k + 1], Q_[:, k + 1], V_[:, k + 1], W_[:, k + 1] = p, q, v, w
    return Tracks(np.arange(steps + 1) * dt, P_, Q_, V_, W_), p_mean, q_mean


def noisy_measurements(
    tracks: Tracks, pos_sigma: float, rot_sigma: float, rng: np.random.Generator
) -> tuple[FloatArray, FloatArray]:
    """Perceived poses (N, T, 3) m and (N, T, 4) with per-axis σ ``pos_sigma`` m, ``rot_sigma`` rad."""
    zp = tracks.p_world_obj + rng.normal(0.0, pos_sigma, tracks.p_world_obj.shape)
    zq = quat_mul(rotvec_to_quat(rng.normal(0.0, rot_sigma, tracks.p_world_obj.shape)), tracks.q_world_obj)
    return zp, zq


def pose_errors(
    p_est: FloatArray, q_est: FloatArray, p_true: FloatArray, q_true: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Position error norm (m) and geodesic rotation error (rad), elementwise over leading dims."""
    ep = np.linalg.norm(p_est - p_true, axis=-1)
    er = np.linalg.norm(quat_to_rotvec(quat_mul(q_est, quat_conj(q_true))), axis=-1)
    return ep, er


def nees(ekf: BatchedPoseEKF, p: FloatArray, q: FloatArray, v: FloatArray, w: FloatArray) -> FloatArray:
    """Normalised estimation error squared ``eᵀ P⁻¹ e`` (N,) of the 12-D error against the truth."""
    e = np.concatenate(
        [p - ekf.p, quat_to_rotvec(quat_mul(q, quat_conj(ekf.q))), v - ekf.v, w - ekf.w], axis=-1
    )
    return np.einsum("ni,ni->n", e, np.linalg.solve(ekf.P, e[..., None])[..., 0])


@dataclass(frozen=True)
class BlackoutResult:
    """Per-trial outcome of :func:`run_blackout`."""

    pos_err_end: FloatArray
    """(N,) m: position error at the end of the blackout."""
    rot_err_end: FloatArray
    """(N,) rad: rotation error at the end of the blackout."""
    pos_sigma3_end: FloatArray
    """(N,) m: the filter's 3σ position radius at the end of the blackout."""
    first_accepted: FloatArray
    """(N,) bool: the first measurement after the blackout passed the gate (or re-initialised)."""
    recover_steps: FloatArray
    """(N,) steps after the blackout until the position error is below ``recover_tol`` (inf: never)."""
    pos_err_after: FloatArray
    """(N, K) m: position error on each step after the blackout."""
    p_est_end: FloatArray
    """(N, 3) m: estimated position at the end of the blackout."""
    p_samples_end: FloatArray
    """(N, M, 3) m: belief samples at the end of the blackout."""


def run_blackout(
    cfg: EKFConfig,
    tracks: Tracks,
    obs_steps: int,
    blackout_steps: int,
    rng: np.random.Generator,
    pos_sigma: float = 0.005,
    rot_sigma: float = math.radians(2.0),
    recover_tol: float = 0.01,
    n_samples: int = 64,
) -> BlackoutResult:
    """Observe ``obs_steps`` steps (10 Hz in the bench), black out ``blackout_steps``, observe again.

    The filter is initialised from the first measurement, then predicts and updates every step of
    ``tracks`` (``dt`` = track sampling); during the blackout the measurement is absent, so the
    filter follows its loss mode.  Returns errors at the blackout's end and the recovery after it.
    """
    n, T = tracks.p_world_obj.shape[:2]
    dt = float(tracks.t[1] - tracks.t[0])
    zp, zq = noisy_measurements(tracks, pos_sigma, rot_sigma, rng)
    ekf = BatchedPoseEKF(n, cfg)
    ekf.update(zp[:, 0], zq[:, 0])
    end = obs_steps + blackout_steps
    if end >= T:
        raise ValueError("tracks too short for the requested observation + blackout")
    nothing = np.zeros(n, dtype=bool)
    after_err = []
    first_acc = None
    res_end = None
    for k in range(1, T):
        ekf.predict(dt)
        if obs_steps < k <= end:
            ekf.update(zp[:, k], zq[:, k], nothing)
        else:
            acc = ekf.update(zp[:, k], zq[:, k])
            if k == end + 1:
                first_acc = acc
        if k == end:
            ep, er = pose_errors(ekf.p, ekf.q, tracks.p_world_obj[:, k], tracks.q_world_obj[:, k])
            res_end = (ep, er, ekf.pos_sigma3, ekf.p.copy(), ekf.sample(n_samples, rng)[0])
        if k > end:
            after_err.append(np.linalg.norm(ekf.p - tracks.p_world_obj[:, k], axis=-1))
    after = np.stack(after_err, 1)
    below = after < recover_tol
    rec = np.where(below.any(1), below.argmax(1) + 1, np.inf)
    assert res_end is not None and first_acc is not None
    return BlackoutResult(res_end[0], res_end[1], res_end[2], first_acc, rec, after, res_end[3], res_end[4])


__all__ = [
    "BlackoutResult",
    "Tracks",
    "linear_tracks",
    "model_tracks",
    "nees",
    "noisy_measurements",
    "pose_errors",
    "random_tracks",
    "run_blackout",
    "speed_change_tracks",
]
