"""Closed-form object paths of the dynamic-grasping literature, batched and keyed per episode.

Next to karl's own straight-line patterns (family ``bounce`` of :mod:`karl.sim.motion`: linear,
random, disruptive, reflected at the workspace walls), a motion of ``motions.toml`` may name a
``family`` whose pose is a function of the episode's motion time ``t`` (s) alone:

==============  ==========================================================================
``arc``         circle about the robot base's z axis (the world z axis: the base is at the
                origin) at a radius drawn among those whose arc inside the workspace is at least
                :data:`MIN_ARC_LENGTH` long; tangential speed ``U(speed)``; the angle swings back at
                the arc's ends; the object turns with the angle (a turntable).
``sinusoid``    along a horizontal line at ``U(speed)`` (back and forth between the workspace
                walls), displaced across it by ``A sin(2π f t + φ)`` with ``A ~ U(amplitude)``,
                ``f ~ U(frequency)``; the across direction is horizontal (``planar``) or tilted
                by a random angle out of the table plane.
``conveyor``    along a horizontal line, speed ``v̄ (1 + a sin(2π t / T + φ))`` with mean
                ``v̄ ~ U(speed)``, ``a = speed_variation``, ``T ~ U(speed_period)``; back and forth
                between the workspace walls (a shuttle conveyor).
``bspline``     closed uniform cubic B-spline interpolating ``waypoints`` random points of the
                workspace (inset by 10 % per side), run at ``U(speed)`` (arc-length parametrised).
``spin``        rotation in place at ``U(spin_rate_deg)`` with a random sense, about z
                (``planar``) or a random axis.
``trajectory``  a file's samples (:mod:`karl.sim.trajectory_file`), interpolated.
==============  ==========================================================================

Every closed-form family starts with a random yaw about z; ``planar`` paths stay on the table
(the workspace's lowest z), the others at a random height (``bspline``: random heights per
waypoint).  Positions of the closed-form families are clipped to the workspace box (a no-op but
for a B-spline's overshoot).  Velocities (``v_world`` m/s, ``w_world`` rad/s, world frame) are
central differences over ±:data:`VELOCITY_STEP`.

Keyed draws (:mod:`karl.sim.keyed_random`, stream ``MOTION_FAMILY``): the path's numbers are the
uniforms of counter 0 — 0 yaw, 1 speed, 2 sense of travel, 3–5 a point in the box, 6 height,
7 heading (``arc``: radius), 8 start along the path, 9 amplitude / speed period / spin rate,
10 frequency, 11 phase, 12 tilt of the sinusoid's across direction — and normals 0–2 of
counter 0 (the spin axis); the B-spline's waypoints are the uniforms of counter 1.  An episode's
path therefore depends on its key, pattern and workspace only, at any control rate.

Per-env numbers live in a (k, :data:`N_PARAMS`) array, column 0 the start yaw (rad):

* arc: 1 radius (m), 2–3 angle range (rad), 4 start angle, 5 angular rate (rad/s, signed), 6 z (m);
* sinusoid / conveyor: 1–3 the line's start ``c`` (m), 4–6 its unit direction ``d``, 7–9 the unit
  across direction ``n`` (sinusoid), 10 the line's length L (m), 11 start distance along it,
  12 signed speed (m/s), 13 amplitude (m) / speed variation, 14 frequency (Hz) / period (s), 15 phase;
* bspline: 1 waypoint count M, 2 loop length (m), 3 speed (m/s), 4 start (m along the loop),
  8… the M control points (m, row-major), from column 32 the loop's length (m) at the parameters
  ``j / ARC_SAMPLES``, j = 0 … ``ARC_SAMPLES · M`` (piecewise linear in between);
* spin: 1–3 position (m), 4–6 unit axis, 7 rate (rad/s, signed);
* trajectory: 1 index of the trajectory in the caller's list.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from karl.errors import ConfigError, UnknownNameError
from karl.geometry import quat_conj, quat_mul, quat_to_rotvec, rotvec_to_quat
from karl.sim import keyed_random as kr

#: Family names; a motion's ``family`` code is its index here.
FAMILIES = ("bounce", "arc", "sinusoid", "conveyor", "bspline", "spin", "trajectory")
BOUNCE, ARC, SINUSOID, CONVEYOR, BSPLINE, SPIN, TRAJECTORY = range(len(FAMILIES))
#: Families whose path is closed-form (drawn per episode, clipped to the workspace).
CLOSED_FORM = (ARC, SINUSOID, CONVEYOR, BSPLINE, SPIN)
#: Most waypoints a B-spline may have.
MAX_WAYPOINTS = 8
#: Samples per B-spline segment of the arc-length table that makes its speed uniform.
ARC_SAMPLES = 16
_TABLE = 8 + 3 * MAX_WAYPOINTS  # first column of the B-spline's arc-length table
#: Columns of the per-env parameter array (module docstring).
N_PARAMS = _TABLE + ARC_SAMPLES * MAX_WAYPOINTS + 1
#: s, half-width of the central difference giving a closed-form path's velocities.
VELOCITY_STEP = 1e-3
#: m, shortest arc an ``arc`` radius must give inside the workspace.
MIN_ARC_LENGTH = 0.05
#: Fraction of the workspace's size kept free on each side of the B-spline's waypoints.
WAYPOINT_INSET = 0.1
_N_UNIFORM = 13


def family_code(name: str) -> int:
    """Index of family ``name`` in :data:`FAMILIES` (unknown names list the known ones)."""
    if name not in FAMILIES:
        raise UnknownNameError("motion family", name, FAMILIES)
    return FAMILIES.index(name)


def check_family(cfg) -> None:
    """Family-specific checks of a :class:`~karl.sim.config.MotionConfig` (ConfigError otherwise)."""
    code = family_code(cfg.family)
    where = f"motion {cfg.name} (family {cfg.family})"
    if code != BOUNCE and (cfg.rotation_deg > 0 or cfg.has_spikes or cfg.direction_change_period > 0):
        raise ConfigError(f"{where}: rotation_deg, spikes and direction changes belong to the bounce family")
    if (code == TRAJECTORY) != bool(cfg.trajectory_file):
        raise ConfigError(f"{where}: trajectory_file is set exactly for the trajectory family")
    ordered = lambda r: 0 <= r[0] <= r[1]  # noqa: E731
    if code == SINUSOID and not (ordered(cfg.amplitude) and ordered(cfg.frequency)):
        raise ConfigError(f"{where}: amplitude (m) and frequency (Hz) need 0 ≤ low ≤ high")
    if code == CONVEYOR and not (0 <= cfg.speed_variation <= 1 and 0 < cfg.speed_period[0] <= cfg.speed_period[1]):
        raise ConfigError(f"{where}: need speed_variation in [0, 1] and 0 < speed_period[0] ≤ speed_period[1] s")
    if code == BSPLINE and not 3 <= cfg.waypoints <= MAX_WAYPOINTS:
        raise ConfigError(f"{where}: waypoints must be in [3, {MAX_WAYPOINTS}] (got {cfg.waypoints})")
    if code == SPIN and not ordered(cfg.spin_rate_deg):
        raise ConfigError(f"{where}: spin_rate_deg needs 0 ≤ low ≤ high")


# ---------------------------------------------------------------------------------------- draws
def draw(cfg, keys: np.ndarray, lower: np.ndarray, upper: np.ndarray, trajectory_index: int = 0) -> np.ndarray:
    """Per-episode numbers (k, :data:`N_PARAMS`) of closed-form family ``cfg.family`` for episode
    keys ``keys`` (k,) inside the box ``[lower, upper]`` (3,) m (module docstring)."""
    code = family_code(cfg.family)
    k = keys.shape[0]
    out = np.zeros((k, N_PARAMS))
    if code == TRAJECTORY:
        out[:, 1] = trajectory_index
        return out
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    U = kr.uniform(keys, 0, kr.Stream.MOTION_FAMILY, _N_UNIFORM)
    Z = kr.normal(keys, 0, kr.Stream.MOTION_FAMILY, 3)
    span = lambda r, u: r[0] + u * (r[1] - r[0])  # noqa: E731
    out[:, 0] = -np.pi + 2.0 * np.pi * U[:, 0]
    speed = span(cfg.speed, U[:, 1])
    sense = np.where(U[:, 2] < 0.5, -1.0, 1.0)
    z = lo[2] if cfg.planar else span((lo[2], hi[2]), U[:, 6])
    if code == ARC:
        radii, theta = _arc_table(tuple(lo[:2]), tuple(hi[:2]))
        j = np.minimum((U[:, 7] * radii.size).astype(int), radii.size - 1)
        r, (ta, tb) = radii[j], theta[j].T
        out[:, 1], out[:, 2], out[:, 3] = r, ta, tb
        out[:, 4] = span((ta, tb), U[:, 8])
        out[:, 5] = sense * speed / r
        out[:, 6] = z
    elif code in (SINUSOID, CONVEYOR):
        alpha = -np.pi + 2.0 * np.pi * U[:, 7]
        d = np.stack([np.cos(alpha), np.sin(alpha), np.zeros(k)], 1)
        box_lo, box_hi = np.tile(lo, (k, 1)), np.tile(hi, (k, 1))
        if code == SINUSOID:
            beta = np.zeros(k) if cfg.planar else (U[:, 12] - 0.5) * np.pi
            n = np.stack([-np.sin(alpha) * np.cos(beta), np.cos(alpha) * np.cos(beta), np.sin(beta)], 1)
            room = np.where(np.abs(n) > 1e-9, 0.5 * (hi - lo) / np.maximum(np.abs(n), 1e-9), np.inf).min(axis=1)
            amp = np.minimum(span(cfg.amplitude, U[:, 9]), 0.9 * room)
            box_lo, box_hi = box_lo + amp[:, None] * np.abs(n), box_hi - amp[:, None] * np.abs(n)
            out[:, 7:10], out[:, 13] = n, amp
            out[:, 14] = span(cfg.frequency, U[:, 10])
        else:
            out[:, 13] = cfg.speed_variation
            out[:, 14] = span(cfg.speed_period, U[:, 9])
        c0 = box_lo + U[:, 3:6] * (box_hi - box_lo)
        if cfg.planar or code == CONVEYOR:  # a conveyor runs level, at its drawn height
            c0[:, 2] = z
        start, length = _segment_in_box(c0, d, box_lo, box_hi)
        out[:, 1:4], out[:, 4:7], out[:, 10] = start, d, length
        out[:, 11] = U[:, 8] * length
        out[:, 12] = sense * speed
        out[:, 15] = 2.0 * np.pi * U[:, 11]
    elif code == BSPLINE:
        m = cfg.waypoints
        W = kr.uniform(keys, 1, kr.Stream.MOTION_FAMILY, 3 * MAX_WAYPOINTS)[:, : 3 * m].reshape(k, m, 3)
        waypoints = lo + (WAYPOINT_INSET + (1.0 - 2.0 * WAYPOINT_INSET) * W) * (hi - lo)
        if cfg.planar:
            waypoints[:, :, 2] = lo[2]
        ctrl = np.einsum("ij,kjd->kid", _interpolation_inverse(m), waypoints)  # (k, m, 3)
        u = np.linspace(0.0, m, ARC_SAMPLES * m + 1)
        pts = _bspline_points(ctrl, np.broadcast_to(u, (k, u.size)))
        cum = np.concatenate([np.zeros((k, 1)), np.cumsum(np.linalg.norm(np.diff(pts, axis=1), axis=2), axis=1)], 1)
        length = np.maximum(cum[:, -1], 1e-9)
        out[:, 1], out[:, 2], out[:, 3] = m, length, speed
        out[:, 4] = U[:, 8] * length
        out[:, 8 : 8 + 3 * m] = ctrl.reshape(k, 3 * m)
        out[:, _TABLE : _TABLE + cum.shape[1]] = cum
    elif code == SPIN:
        out[:, 1:4] = lo + U[:, 3:6] * (hi - lo)
        out[:, 3] = z
        axis = np.tile([0.0, 0.0, 1.0], (k, 1)) if cfg.planar else Z / (np.linalg.norm(Z, axis=1, keepdims=True) + 1e-12)
        out[:, 4:7] = axis
        out[:, 7] = sense * np.deg2rad(span(cfg.spin_rate_deg, U[:, 9]))
    return out


@lru_cache(maxsize=16)
def _arc_table(lo_xy: tuple[float, float], hi_xy: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Radii (R,) m about the z axis whose longest arc inside the box ``[lo_xy, hi_xy]`` is at least
    :data:`MIN_ARC_LENGTH`, and that arc's angle range (R, 2) rad (shrunk by one grid cell)."""
    lo, hi = np.asarray(lo_xy), np.asarray(hi_xy)
    nearest = np.clip(0.0, lo, hi)
    corners = np.array([[x, y] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])])
    radii = np.linspace(max(np.hypot(*nearest), 1e-3), np.linalg.norm(corners, axis=1).max(), 64)
    n_theta = 1440
    step = 2.0 * np.pi / n_theta
    theta = -np.pi + (np.arange(n_theta) + 0.5) * step
    x, y = radii[:, None] * np.cos(theta), radii[:, None] * np.sin(theta)
    inside = (x >= lo[0]) & (x <= hi[0]) & (y >= lo[1]) & (y <= hi[1])  # (R, n_theta)
    full = inside.all(axis=1)
    # longest run of inside cells per radius, going round once from an outside cell
    start = np.argmin(inside, axis=1)
    order = np.take_along_axis(inside, (np.arange(n_theta) + start[:, None]) % n_theta, axis=1)
    count = np.cumsum(order, axis=1)
    run = count - np.maximum.accumulate(np.where(order, 0, count), axis=1)
    best, best_end = run.max(axis=1), run.argmax(axis=1)
    first = (best_end - best + 2 + start) % n_theta  # the run shrunk by one cell at each end
    cells = np.where(full, n_theta - 1, best - 3)
    ta = np.where(full, theta[0], theta[first])
    tb = ta + cells * step
    ok = (cells > 0) & (radii * (tb - ta) >= MIN_ARC_LENGTH)
    keep_r, keep_t = radii[ok].tolist(), np.stack([ta, tb], 1)[ok].tolist()
    if not keep_r:
        raise ConfigError(f"workspace {list(lo_xy)}–{list(hi_xy)} m has no arc of {MIN_ARC_LENGTH} m about the base")
    return np.array(keep_r), np.array(keep_t)


def _segment_in_box(c0: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The part of the lines ``c0 + s d`` (k, 3) inside the boxes ``[lo, hi]`` (k, 3) (slab test):
    its start point (k, 3) and length (k,) m (``c0`` lies inside, ``d`` has unit length)."""
    flat = np.abs(d) < 1e-12
    safe = np.where(flat, 1.0, d)
    s1, s2 = (lo - c0) / safe, (hi - c0) / safe
    s_min = np.where(flat, -np.inf, np.minimum(s1, s2)).max(axis=1)
    s_max = np.where(flat, np.inf, np.maximum(s1, s2)).min(axis=1)
    s_min, s_max = np.minimum(s_min, 0.0), np.maximum(s_max, 0.0)
    return c0 + s_min[:, None] * d, s_max - s_min


@lru_cache(maxsize=MAX_WAYPOINTS)
def _interpolation_inverse(m: int) -> np.ndarray:
    """(m, m) map from waypoints to the control points of the closed uniform cubic B-spline through
    them: the curve at knot i is ``(C[i-1] + 4 C[i] + C[i+1]) / 6``, a circulant system."""
    A = np.zeros((m, m))
    for i in range(m):
        A[i, i], A[i, (i - 1) % m], A[i, (i + 1) % m] = 4.0 / 6.0, 1.0 / 6.0, 1.0 / 6.0
    return np.linalg.inv(A)


def _bspline_points(ctrl: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Closed uniform cubic B-spline with control points ``ctrl`` (k, m, 3) at parameters ``u``
    (k, s) in [0, m] (knot i at u = i): points (k, s, 3)."""
    m = ctrl.shape[1]
    i = np.floor(u).astype(int)
    tau = (u - i)[..., None]
    b0, b3 = (1.0 - tau) ** 3 / 6.0, tau**3 / 6.0
    b1 = (3.0 * tau**3 - 6.0 * tau**2 + 4.0) / 6.0
    b2 = (-3.0 * tau**3 + 3.0 * tau**2 + 3.0 * tau + 1.0) / 6.0
    rows = np.arange(ctrl.shape[0])[:, None]
    c = lambda off: ctrl[rows, (i + off) % m]  # noqa: E731
    return b0 * c(-1) + b1 * c(0) + b2 * c(1) + b3 * c(2)


def _arc_to_param(cum: np.ndarray, ell: np.ndarray) -> np.ndarray:
    """B-spline parameters (k,) at arc lengths ``ell`` (k,) m, from the length table ``cum`` (k, S)
    (lengths at parameters ``j / ARC_SAMPLES``), linear between its entries."""
    k, n = cum.shape
    offset = np.arange(k)[:, None] * (cum[:, -1].max() + 1.0)  # rows stacked into one sorted array
    j = np.searchsorted((cum + offset).ravel(), ell + offset[:, 0], side="right") - 1 - np.arange(k) * n
    j = np.clip(j, 0, n - 2)
    rows = np.arange(k)
    c0, c1 = cum[rows, j], cum[rows, j + 1]
    return (j + (ell - c0) / np.maximum(c1 - c0, 1e-12)) / ARC_SAMPLES


# ------------------------------------------------------------------------------------ evaluation
def _reflect(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """``x`` folded into ``[lo, hi]`` like a point bouncing between two walls (a triangle wave)."""
    span = hi - lo
    y = np.mod(x - lo, 2.0 * np.where(span > 0, span, 1.0))
    return np.where(span > 0, lo + np.where(y > span, 2.0 * span - y, y), lo)


def _yaw_quat(yaw: np.ndarray) -> np.ndarray:
    """Rotations about z by ``yaw`` (k,) rad as wxyz (k, 4)."""
    return np.stack([np.cos(0.5 * yaw), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(0.5 * yaw)], 1)


def pose(code: int, par: np.ndarray, t: np.ndarray, trajectories=()) -> tuple[np.ndarray, np.ndarray]:
    """``(p_world_obj (k, 3) m, q_world_obj (k, 4) wxyz)`` of family ``code`` at motion times ``t``
    (k,) s for per-env numbers ``par`` (k, :data:`N_PARAMS`); ``trajectories`` indexed by column 1
    for the trajectory family."""
    k = par.shape[0]
    yaw = par[:, 0]
    if code == ARC:
        th = _reflect(par[:, 4] + par[:, 5] * t, par[:, 2], par[:, 3])
        p = np.stack([par[:, 1] * np.cos(th), par[:, 1] * np.sin(th), par[:, 6]], 1)
        return p, _yaw_quat(yaw + th - par[:, 4])
    if code in (SINUSOID, CONVEYOR):
        if code == SINUSOID:
            s = par[:, 11] + par[:, 12] * t
        else:  # ∫ v̄ (1 + a sin(2π t / T + φ)) dt
            w = 2.0 * np.pi / par[:, 14]
            s = par[:, 11] + par[:, 12] * (t + par[:, 13] / w * (np.cos(par[:, 15]) - np.cos(w * t + par[:, 15])))
        s = _reflect(s, np.zeros(k), par[:, 10])
        p = par[:, 1:4] + s[:, None] * par[:, 4:7]
        if code == SINUSOID:
            p = p + (par[:, 13] * np.sin(2.0 * np.pi * par[:, 14] * t + par[:, 15]))[:, None] * par[:, 7:10]
        return p, _yaw_quat(yaw)
    if code == BSPLINE:
        p = np.empty((k, 3))
        for m in np.unique(par[:, 1].astype(int)).tolist():
            sel = par[:, 1].astype(int) == m
            ps = par[sel]
            u = _arc_to_param(ps[:, _TABLE : _TABLE + ARC_SAMPLES * m + 1], np.mod(ps[:, 4] + ps[:, 3] * t[sel], ps[:, 2]))
            p[sel] = _bspline_points(ps[:, 8 : 8 + 3 * m].reshape(-1, m, 3), u[:, None])[:, 0]
        return p, _yaw_quat(yaw)
    if code == SPIN:
        spin = rotvec_to_quat(par[:, 4:7] * (par[:, 7] * t)[:, None])
        return par[:, 1:4].copy(), quat_mul(spin, _yaw_quat(yaw))
    if code == TRAJECTORY:
        p, q = np.empty((k, 3)), np.empty((k, 4))
        index = par[:, 1].astype(int)
        for j in np.unique(index).tolist():
            sel = index == j
            p[sel], q[sel] = trajectories[j].pose(t[sel])
        return p, q
    raise ValueError(f"family {code} has no closed-form pose")


def velocities(code: int, par: np.ndarray, t: np.ndarray, trajectories=()) -> tuple[np.ndarray, np.ndarray]:
    """``(v_world (k, 3) m/s, w_world (k, 3) rad/s)`` at times ``t``: central differences of :func:`pose`
    (one-sided at motion time 0)."""
    t0, t1 = np.maximum(t - VELOCITY_STEP, 0.0), t + VELOCITY_STEP
    p0, q0 = pose(code, par, t0, trajectories)
    p1, q1 = pose(code, par, t1, trajectories)
    span = (t1 - t0)[:, None]
    return (p1 - p0) / span, quat_to_rotvec(quat_mul(q1, quat_conj(q0))) / span
