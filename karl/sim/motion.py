"""Batched object motion generators (KARL §V-A patterns) inside a workspace box.

State per env (world frame): position ``p_world_obj`` (N, 3) m, orientation
``q_world_obj`` (N, 4) wxyz, linear velocity ``v_world`` (N, 3) m/s and angular velocity
``w_world`` (N, 3) rad/s.  All envs share one :class:`~karl.sim.config.MotionConfig` per
call to :meth:`ObjectMotion.reset`, but each env may be assigned its own pattern.

Rules (documented choices where the paper is silent):

* Start on a workspace boundary face, moving inwards (direction uniform over the inward
  hemisphere; planar motions pick one of the four vertical faces and move in the plane).
* Speed is drawn once per episode, uniform in the pattern's ``speed`` range.
* At a boundary the velocity component normal to it is reflected, so the object never
  leaves the workspace; the lower z bound is raised by the object's rest height so the
  object stays on or above the table.
* ``random``: every ``direction_change_period`` s a new inward-biased direction; every
  ``rotation_period`` s a new rotation segment whose angle about each of x, y, z is
  uniform in [0, rotation_deg] with a random sign (planar: about z only).
* ``disruptive``: every U(spike_interval) s the velocity becomes a horizontal spike of
  U(spike_speed) m/s for ``spike_duration`` s, then the regular velocity returns.
"""

from __future__ import annotations

import numpy as np

from karl.geometry import quat_mul, quat_normalize, rotvec_to_quat
from karl.sim.config import MotionConfig, Workspace


class ObjectMotion:
    """Scripted motion of N objects.  Arrays are (N, ...) and updated in place."""

    def __init__(self, n: int, workspace: Workspace, rest_height: float) -> None:
        self.n = n
        self.workspace = workspace
        self.lower = np.asarray(workspace.lower, float).copy()
        self.upper = np.asarray(workspace.upper, float).copy()
        self.lower[2] = max(self.lower[2], 0.0) + rest_height
        self.upper[2] = max(self.upper[2], self.lower[2] + 1e-3)
        self.rest_height = rest_height
        self.p_world_obj = np.zeros((n, 3))
        self.q_world_obj = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
        self.v_world = np.zeros((n, 3))  # current (possibly spiking) velocity
        self.v_base = np.zeros((n, 3))  # regular velocity
        self.w_world = np.zeros((n, 3))
        self.speed = np.zeros(n)
        self.planar = np.zeros(n, bool)
        self.rot_max = np.zeros(n)  # rad per segment and axis
        self.rot_period = np.ones(n)
        self.dir_period = np.zeros(n)
        self.t_rot = np.zeros(n)
        self.t_dir = np.zeros(n)
        self.spike_on = np.zeros(n, bool)
        self.spike_t = np.zeros(n)  # time until next spike change
        self.spike_cfg = np.zeros((n, 5))  # speed_lo, speed_hi, duration, int_lo, int_hi

    def reset(self, idx: np.ndarray, cfg: MotionConfig, rng: np.random.Generator) -> None:
        """Start envs ``idx`` on a boundary face with motion pattern ``cfg``."""
        idx = np.asarray(idx, dtype=int)
        k = idx.size
        if k == 0:
            return
        lo, hi = self.lower, self.upper
        planar = cfg.planar
        p = lo + rng.random((k, 3)) * (hi - lo)
        if planar:
            p[:, 2] = lo[2]
            axis = rng.integers(0, 2, k)
        else:
            axis = rng.integers(0, 3, k)
        side = rng.integers(0, 2, k)
        rows = np.arange(k)
        p[rows, axis] = np.where(side == 0, lo[axis], hi[axis])
        inward = np.where(side == 0, 1.0, -1.0)
        d = rng.normal(size=(k, 3))
        if planar:
            d[:, 2] = 0.0
        d[rows, axis] = np.abs(d[rows, axis]) * inward
        d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-12
        speed = rng.uniform(cfg.speed[0], cfg.speed[1], k)
        self.p_world_obj[idx] = p
        yaw = rng.uniform(-np.pi, np.pi, k)
        self.q_world_obj[idx] = rotvec_to_quat(np.stack([np.zeros(k), np.zeros(k), yaw], 1))
        self.speed[idx] = speed
        self.v_base[idx] = d * speed[:, None]
        self.v_world[idx] = self.v_base[idx]
        self.planar[idx] = planar
        self.rot_max[idx] = np.deg2rad(cfg.rotation_deg)
        self.rot_period[idx] = cfg.rotation_period
        self.dir_period[idx] = cfg.direction_change_period
        self.t_rot[idx] = 0.0
        self.t_dir[idx] = cfg.direction_change_period
        self.w_world[idx] = 0.0
        self._new_rotation(idx, rng)
        self.spike_on[idx] = False
        self.spike_cfg[idx] = [cfg.spike_speed[0], cfg.spike_speed[1], cfg.spike_duration, *cfg.spike_interval]
        has = cfg.spike_duration > 0
        self.spike_t[idx] = rng.uniform(cfg.spike_interval[0], cfg.spike_interval[1], k) if has else np.inf

    def _new_rotation(self, idx: np.ndarray, rng: np.random.Generator) -> None:
        idx = idx[self.rot_max[idx] > 0]
        if idx.size == 0:
            return
        k = idx.size
        ang = rng.uniform(0.0, 1.0, (k, 3)) * self.rot_max[idx, None] * rng.choice([-1.0, 1.0], (k, 3))
        ang[self.planar[idx], :2] = 0.0
        self.w_world[idx] = ang / self.rot_period[idx, None]
        self.t_rot[idx] = self.rot_period[idx]

    def step(self, dt: float, rng: np.random.Generator) -> None:
        """Advance every env by ``dt`` seconds."""
        # direction changes (random pattern)
        active = self.dir_period > 0
        self.t_dir[active] -= dt
        chg = np.where(active & (self.t_dir <= 0))[0]
        if chg.size:
            d = rng.normal(size=(chg.size, 3))
            d[self.planar[chg], 2] = 0.0
            # bias towards the workspace centre so the object does not hug a wall
            c = 0.5 * (self.lower + self.upper) - self.p_world_obj[chg]
            c[self.planar[chg], 2] = 0.0
            d = d / (np.linalg.norm(d, axis=1, keepdims=True) + 1e-12)
            d += 0.5 * c / (np.linalg.norm(c, axis=1, keepdims=True) + 1e-12)
            d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-12
            self.v_base[chg] = d * self.speed[chg, None]
            self.t_dir[chg] = self.dir_period[chg]
        # rotation segments
        self.t_rot -= dt
        self._new_rotation(np.where(self.t_rot <= 0)[0], rng)
        # spikes (disruptive pattern)
        self.spike_t -= dt
        flip = np.where(self.spike_t <= 0)[0]
        if flip.size:
            on = ~self.spike_on[flip]
            start, stop = flip[on], flip[~on]
            if start.size:
                ang = rng.uniform(-np.pi, np.pi, start.size)
                s = rng.uniform(self.spike_cfg[start, 0], self.spike_cfg[start, 1])
                self.v_world[start] = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], 1) * s[:, None]
                self.spike_t[start] = self.spike_cfg[start, 2]
                self.spike_on[start] = True
            if stop.size:
                self.spike_t[stop] = rng.uniform(self.spike_cfg[stop, 3], self.spike_cfg[stop, 4])
                self.spike_on[stop] = False
        v = np.where(self.spike_on[:, None], self.v_world, self.v_base)
        p = self.p_world_obj + v * dt
        # reflect at the workspace boundary
        below, above = p < self.lower, p > self.upper
        p = np.where(below, 2 * self.lower - p, p)
        p = np.where(above, 2 * self.upper - p, p)
        p = np.clip(p, self.lower, self.upper)
        flipmask = below | above
        v = np.where(flipmask, -v, v)
        self.v_base = np.where(flipmask & ~self.spike_on[:, None], -self.v_base, self.v_base)
        self.v_world = v
        self.p_world_obj = p
        # orientation: q <- exp(w dt) ⊗ q  (w in the world frame)
        moving = np.any(self.w_world != 0, axis=1)
        if moving.any():
            dq = rotvec_to_quat(self.w_world[moving] * dt)
            self.q_world_obj[moving] = quat_normalize(quat_mul(dq, self.q_world_obj[moving]))
