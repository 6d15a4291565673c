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

from karl.geometry.jit import njit, quat_mul_into, quat_normalize_inplace, rotvec_to_quat_into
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
        self._tables: dict[tuple[MotionConfig, ...], np.ndarray] = {}  # per-pattern numbers, see reset_mixed

    def reset(self, idx: np.ndarray, cfg: MotionConfig, rng: np.random.Generator) -> None:
        """Start envs ``idx`` on a boundary face with motion pattern ``cfg``."""
        idx = np.asarray(idx, dtype=int)
        self.reset_mixed(idx, [cfg], np.zeros(idx.size, int), rng)

    def reset_mixed(
        self, idx: np.ndarray, cfgs: list[MotionConfig], which: np.ndarray, rng: np.random.Generator
    ) -> None:
        """Start envs ``idx`` on a boundary face, env ``idx[i]`` with pattern ``cfgs[which[i]]``.

        One vectorised pass whatever the mix of patterns (the per-pattern numbers are gathered
        into per-env arrays first).
        """
        idx = np.asarray(idx, dtype=int)
        k = idx.size
        if k == 0:
            return
        which = np.asarray(which, dtype=int)
        table = self._pattern_table(cfgs)[which]  # (k, 11)
        planar = table[:, 0] > 0
        lo, hi = self.lower, self.upper
        p = lo + rng.random((k, 3)) * (hi - lo)
        p[planar, 2] = lo[2]
        axis = np.minimum((rng.random(k) * np.where(planar, 2, 3)).astype(int), 2)  # planar: x or y face
        side = (rng.random(k) < 0.5).astype(int)  # 0: lower face, 1: upper face
        rows = np.arange(k)
        p[rows, axis] = np.where(side == 0, lo[axis], hi[axis])
        inward = np.where(side == 0, 1.0, -1.0)
        d = rng.normal(size=(k, 3))
        d[planar, 2] = 0.0
        d[rows, axis] = np.abs(d[rows, axis]) * inward
        d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-12
        speed = table[:, 1] + rng.random(k) * (table[:, 2] - table[:, 1])
        self.p_world_obj[idx] = p
        yaw = rng.uniform(-np.pi, np.pi, k)
        q = np.zeros((k, 4))
        q[:, 0], q[:, 3] = np.cos(yaw / 2), np.sin(yaw / 2)  # rotation by yaw about z
        self.q_world_obj[idx] = q
        self.speed[idx] = speed
        self.v_base[idx] = d * speed[:, None]
        self.v_world[idx] = self.v_base[idx]
        self.planar[idx] = planar
        self.rot_max[idx] = table[:, 3]
        self.rot_period[idx] = table[:, 4]
        self.dir_period[idx] = table[:, 5]
        self.t_rot[idx] = 0.0
        self.t_dir[idx] = table[:, 5]
        self.w_world[idx] = 0.0
        self._new_rotation(idx, rng)
        self.spike_on[idx] = False
        self.spike_cfg[idx] = table[:, 6:11]
        interval = table[:, 9] + rng.random(k) * (table[:, 10] - table[:, 9])
        self.spike_t[idx] = np.where(table[:, 8] > 0, interval, np.inf)

    def _pattern_table(self, cfgs: list[MotionConfig]) -> np.ndarray:
        """(M, 11) per-pattern numbers: planar, speed lo/hi, rotation (rad), rotation period,
        direction period, spike speed lo/hi, spike duration, spike interval lo/hi (cached)."""
        key = tuple(cfgs)  # frozen dataclasses: hashed by value
        if key not in self._tables:
            self._tables[key] = np.array([
                [float(c.planar), c.speed[0], c.speed[1], np.deg2rad(c.rotation_deg), c.rotation_period,
                 c.direction_change_period, c.spike_speed[0], c.spike_speed[1], c.spike_duration,
                 c.spike_interval[0], c.spike_interval[1]]
                for c in cfgs
            ], float)
        return self._tables[key]

    def _new_rotation(self, idx: np.ndarray, rng: np.random.Generator) -> None:
        idx = idx[self.rot_max[idx] > 0]
        if idx.size == 0:
            return
        k = idx.size
        u = rng.random((k, 3))
        sign = np.where(rng.random((k, 3)) < 0.5, -1.0, 1.0)
        ang = u * self.rot_max[idx, None] * sign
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
        # translate with reflection at the workspace box, rotate q ← exp(w dt) ⊗ q (w world frame)
        self.p_world_obj, self.v_world, self.v_base, self.q_world_obj = _integrate(
            self.p_world_obj, self.v_world, self.v_base, self.spike_on, self.w_world, self.q_world_obj,
            self.lower, self.upper, float(dt),
        )


@njit
def _integrate(p, v_world, v_base, spike_on, w, q, lower, upper, dt):
    """One motion step per env (new arrays): ``v`` = spike velocity if ``spike_on`` else the regular
    one; ``p ← p + v dt`` reflected at the box ``[lower, upper]`` (the normal velocity component
    flips, for the regular velocity too unless spiking); ``q ← normalize(exp(w dt) ⊗ q)``."""
    n = p.shape[0]
    p2, vw2, vb2, q2 = np.empty_like(p), np.empty_like(v_world), v_base.copy(), q.copy()
    dq = np.empty(4)
    for e in range(n):
        for i in range(3):
            v = v_world[e, i] if spike_on[e] else v_base[e, i]
            x = p[e, i] + v * dt
            lo, hi = lower[i], upper[i]
            hit = x < lo or x > hi
            if x < lo:
                x = 2 * lo - x
            elif x > hi:
                x = 2 * hi - x
            p2[e, i] = min(max(x, lo), hi)
            if hit:
                v = -v
                if not spike_on[e]:
                    vb2[e, i] = -v_base[e, i]
            vw2[e, i] = v
        if w[e, 0] != 0.0 or w[e, 1] != 0.0 or w[e, 2] != 0.0:
            rotvec_to_quat_into(w[e, 0] * dt, w[e, 1] * dt, w[e, 2] * dt, dq)
            quat_mul_into(dq, q[e], q2[e])
            quat_normalize_inplace(q2[e])
            if q2[e, 0] < 0.0:
                for k in range(4):
                    q2[e, k] = -q2[e, k]
    return p2, vw2, vb2, q2
