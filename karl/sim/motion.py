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

Two sources of randomness:

* **keyed** (:meth:`ObjectMotion.reset_keyed`): every draw of an episode comes from its key
  (:mod:`karl.sim.keyed_random`) and the event's number — the start from
  ``(key, MOTION_RESET, 0)``, direction change k (at ``k · direction_change_period``) from
  ``(key, MOTION_DIRECTION, k)``, rotation segment k (from ``k · rotation_period``) from
  ``(key, MOTION_ROTATION, k)``, spike k's velocity and the gap before it from
  ``(key, MOTION_SPIKE, k)`` — on a schedule in the episode's own motion time.  An event takes effect
  at the first step that starts at or after its time, so an episode moves the same at 10 Hz and
  20 Hz up to that quantisation (exactly the same where event times fall on both grids), in any
  env slot, whatever else runs.
* :meth:`ObjectMotion.reset` / :meth:`ObjectMotion.reset_mixed` take a shared ``np.random.Generator``
  only to draw one key per env, then run the keyed path.

:meth:`ObjectMotion.step` takes a ``paused`` mask: paused envs keep pose, velocities, timers and
motion time as they are (the env pauses the mover while the gripper lifts the object).

Families: the rules above are the ``bounce`` family.  A pattern naming another ``family`` (arc,
sinusoid, conveyor, B-spline, spin, or a trajectory file) takes its pose from the closed form of
:mod:`karl.sim.motion_families` at the episode's motion time instead, with its own keyed draws;
the same arrays hold its pose and velocities, and ``paused`` works the same way.
"""

from __future__ import annotations

import math

import numpy as np

from karl.geometry.jit import njit, quat_mul_into, quat_normalize_inplace, rotvec_to_quat_into
from karl.sim import keyed_random as kr
from karl.sim import motion_families as mf
from karl.sim.config import MotionConfig, Workspace

#: Slack (s) when comparing the motion time with an event's time, so that a sum of steps that
#: should land on a boundary (10 × 0.1 s = 1 s) counts as having reached it.
EVENT_TIME_EPS = 1e-9
_S_DIRECTION = np.uint64(int(kr.Stream.MOTION_DIRECTION))
_S_ROTATION = np.uint64(int(kr.Stream.MOTION_ROTATION))
_S_SPIKE = np.uint64(int(kr.Stream.MOTION_SPIKE))


def motion_box(workspace: Workspace, rest_height: float) -> tuple[np.ndarray, np.ndarray]:
    """``(lower (3,), upper (3,))`` m, world frame: the box an object of ``rest_height`` (m, its origin
    above the table when upright) moves in: the workspace with its floor raised by the rest height."""
    lower = np.asarray(workspace.lower, float).copy()
    upper = np.asarray(workspace.upper, float).copy()
    lower[2] = max(lower[2], 0.0) + rest_height
    upper[2] = max(upper[2], lower[2] + 1e-3)
    return lower, upper


class ObjectMotion:
    """Scripted motion of N objects.  Arrays are (N, ...) and updated in place.

    ``rest_height`` (m) is one number for all envs or one per env (N,) (a batch over several
    objects).  Every env moves in its own box :attr:`lower_env` / :attr:`upper_env` (N, 3)
    (:func:`motion_box`); :attr:`lower` / :attr:`upper` (3,) are the box shared by all envs, None
    when the envs' boxes differ.
    """

    def __init__(self, n: int, workspace: Workspace, rest_height: float | np.ndarray) -> None:
        self.n = n
        self.workspace = workspace
        h = np.broadcast_to(np.asarray(rest_height, float), (n,))
        boxes = {float(x): motion_box(workspace, float(x)) for x in np.unique(h).tolist()}
        self.lower_env = np.array([boxes[float(x)][0] for x in h.tolist()]).reshape(n, 3)
        self.upper_env = np.array([boxes[float(x)][1] for x in h.tolist()]).reshape(n, 3)
        shared = len(boxes) == 1
        self.lower: np.ndarray | None = next(iter(boxes.values()))[0] if shared else None
        self.upper: np.ndarray | None = next(iter(boxes.values()))[1] if shared else None
        self.rest_height = float(h[0]) if shared and np.ndim(rest_height) == 0 else h.copy()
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
        self.spike_on = np.zeros(n, bool)
        self.spike_cfg = np.zeros((n, 5))  # speed_lo, speed_hi, duration, int_lo, int_hi
        self._tables: dict[tuple[MotionConfig, ...], np.ndarray] = {}  # per-pattern numbers, see reset_mixed
        # keyed path (reset_keyed): the episode key, its motion time and the next event numbers
        self.keyed = np.zeros(n, bool)
        self.key = np.zeros(n, np.uint64)
        self.t = np.zeros(n)  # motion time of the episode (s): not advanced while paused
        self.next_dir = np.ones(n, np.int64)  # number of the next direction change (at next_dir · period)
        self.next_rot = np.ones(n, np.int64)  # number of the next rotation segment (from next_rot · period)
        self.spike_k = np.zeros(n, np.int64)  # number of the current (on) or next (off) spike
        self.spike_at = np.full(n, np.inf)  # motion time of the next spike switch (start if off, stop if on)
        # other families (karl.sim.motion_families): family code and per-episode path numbers
        self.family = np.zeros(n, np.int8)
        self.path = np.zeros((n, mf.N_PARAMS))
        self.trajectories: list = []  # Trajectory objects the trajectory family's rows index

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
        idx = np.asarray(idx, dtype=int).reshape(-1)
        keys = rng.integers(0, np.iinfo(np.int64).max, idx.size, dtype=np.int64).astype(np.uint64)
        self.reset_keyed(idx, cfgs, which, keys)

    def reset_keyed(self, idx: np.ndarray, cfgs: list[MotionConfig], which: np.ndarray, keys: np.ndarray) -> None:
        """Start envs ``idx`` like :meth:`reset_mixed`, every draw from the episode keys ``keys`` (k,)
        uint64 (:func:`karl.sim.keyed_random.episode_keys`): the episode's motion then depends on
        nothing but its key, pattern and workspace.

        Start draws, ``(key, MOTION_RESET, 0)``: uniforms 0–2 position in the box, 3 face axis,
        4 face side, 5 speed, 6 yaw; normals 0–2 direction.  Rotation segment 0 and the gap
        before spike 0 are drawn here too (their own streams, see the module docstring).
        """
        idx = np.asarray(idx, dtype=int).reshape(-1)
        k = idx.size
        if k == 0:
            return
        keys = np.ascontiguousarray(keys, np.uint64).reshape(-1)
        if keys.shape != (k,):
            raise ValueError(f"need one key per env: {k} envs, {keys.shape[0]} keys")
        which = np.asarray(which, dtype=int).reshape(-1)
        table = self._pattern_table(cfgs)[which]  # (k, 11)
        U = kr.uniform(keys, 0, kr.Stream.MOTION_RESET, 7)
        Z = kr.normal(keys, 0, kr.Stream.MOTION_RESET, 3)
        planar = table[:, 0] > 0
        lo, hi = self.lower_env[idx], self.upper_env[idx]
        p = lo + U[:, 0:3] * (hi - lo)
        p[planar, 2] = lo[planar, 2]
        axis = np.minimum((U[:, 3] * np.where(planar, 2, 3)).astype(int), 2)  # planar: x or y face
        side = (U[:, 4] < 0.5).astype(int)  # 0: lower face, 1: upper face
        rows = np.arange(k)
        p[rows, axis] = np.where(side == 0, lo[rows, axis], hi[rows, axis])
        d = Z.copy()
        d[planar, 2] = 0.0
        d[rows, axis] = np.abs(d[rows, axis]) * np.where(side == 0, 1.0, -1.0)
        d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-12
        speed = table[:, 1] + U[:, 5] * (table[:, 2] - table[:, 1])
        yaw = -np.pi + 2.0 * np.pi * U[:, 6]
        self.p_world_obj[idx] = p
        self.q_world_obj[idx] = np.stack([np.cos(yaw / 2), np.zeros(k), np.zeros(k), np.sin(yaw / 2)], 1)
        self.speed[idx] = speed
        self.v_base[idx] = d * speed[:, None]
        self.v_world[idx] = self.v_base[idx]
        self.planar[idx] = planar
        self.rot_max[idx] = table[:, 3]
        self.rot_period[idx] = table[:, 4]
        self.dir_period[idx] = table[:, 5]
        self.spike_cfg[idx] = table[:, 6:11]
        self.spike_on[idx] = False
        self.keyed[idx] = True
        self.key[idx] = keys
        self.t[idx] = 0.0
        self.next_dir[idx] = 1
        self.next_rot[idx] = 0
        self.spike_k[idx] = 0
        self.spike_at[idx] = np.inf
        self.w_world[idx] = 0.0
        # rotation segment 0 and the first spike's start, as the events of motion time 0
        _keyed_events(idx.astype(np.int64), self.key, self.t, self.planar, self.speed, self.dir_period,
                      self.next_dir, self.rot_max, self.rot_period, self.next_rot, self.w_world, self.spike_cfg,
                      self.spike_on, self.spike_at, self.spike_k, self.v_base, self.v_world, self.p_world_obj,
                      self.lower_env, self.upper_env, True)
        codes = np.array([mf.family_code(c.family) for c in cfgs], np.int8)[which]
        self.family[idx] = codes
        other = codes != mf.BOUNCE
        if other.any():
            self._draw_paths(idx, cfgs, which, keys, other)
            self._place_families(idx[other])

    def _draw_paths(self, idx: np.ndarray, cfgs: list[MotionConfig], which: np.ndarray, keys: np.ndarray,
                    other: np.ndarray) -> None:
        """Per-episode path numbers of the envs ``idx[other]`` of the closed-form families, drawn per
        pattern and motion box (:func:`karl.sim.motion_families.draw` takes one box)."""
        box = np.concatenate([self.lower_env[idx], self.upper_env[idx]], axis=1)  # (k, 6)
        for j in np.unique(which[other]).tolist():
            pat = which == j
            for b in np.unique(box[pat], axis=0):
                sel = pat & (box == b).all(axis=1)
                traj = self._trajectory_index(cfgs[j])
                self.path[idx[sel]] = mf.draw(cfgs[j], keys[sel], b[:3], b[3:], traj)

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

    def step(self, dt: float, rng: np.random.Generator | None = None, paused: np.ndarray | None = None) -> None:
        """Advance every env by ``dt`` seconds; envs with ``paused`` (N,) bool True stay as they are.

        Every env takes its events from its key (``rng`` is accepted for older callers and unused).
        """
        moving = np.ones(self.n, bool) if paused is None else ~np.asarray(paused, bool).reshape(self.n)
        other = self.family != mf.BOUNCE
        bounce = moving & ~other
        keyed = np.flatnonzero(bounce & self.keyed)
        if keyed.size:
            _keyed_events(keyed.astype(np.int64), self.key, self.t, self.planar, self.speed, self.dir_period,
                          self.next_dir, self.rot_max, self.rot_period, self.next_rot, self.w_world, self.spike_cfg,
                          self.spike_on, self.spike_at, self.spike_k, self.v_base, self.v_world, self.p_world_obj,
                          self.lower_env, self.upper_env, False)
        # translate with reflection at the workspace box, rotate q ← exp(w dt) ⊗ q (w world frame)
        self.p_world_obj, self.v_world, self.v_base, self.q_world_obj = _integrate(
            self.p_world_obj, self.v_world, self.v_base, self.spike_on, self.w_world, self.q_world_obj,
            self.lower_env, self.upper_env, float(dt), bounce,
        )
        self.t[moving] += dt
        if other.any():
            self._place_families(np.flatnonzero(moving & other))

    def _trajectory_index(self, cfg: MotionConfig) -> int:
        """Index in :attr:`trajectories` of the file of a trajectory-family pattern (loaded once)."""
        if mf.family_code(cfg.family) != mf.TRAJECTORY:
            return 0
        from karl.sim.trajectory_file import load_trajectory

        traj = load_trajectory(cfg.trajectory_file)
        if traj not in self.trajectories:
            self.trajectories.append(traj)
        return self.trajectories.index(traj)

    def _place_families(self, rows: np.ndarray) -> None:
        """Pose and velocities of rows ``rows`` of the non-bounce families at their motion time."""
        for code in np.unique(self.family[rows]).tolist():
            r = rows[self.family[rows] == code]
            par, t = self.path[r], self.t[r]
            p, q = mf.pose(code, par, t, self.trajectories)
            v, w = mf.velocities(code, par, t, self.trajectories)
            if code in mf.CLOSED_FORM:
                p = np.clip(p, self.lower_env[r], self.upper_env[r])
            self.p_world_obj[r], self.q_world_obj[r] = p, q
            self.v_world[r], self.v_base[r], self.w_world[r] = v, v, w


@njit
def _keyed_events(rows, key, t, planar, speed, dir_period, next_dir, rot_max, rot_period, next_rot, w, spike_cfg,
                  spike_on, spike_at, spike_k, v_base, v_world, p, lower, upper, at_reset):
    """Events due at the motion time ``t[e]`` of each env ``e`` in ``rows`` (arrays updated in place).

    * direction change k (``k · dir_period ≤ t``): ``d = n / |n| + ½ c / |c|``, normalised, with
      ``n`` normals 0–2 of ``(key, MOTION_DIRECTION, k)`` (z = 0 if planar) and ``c`` the way to the
      workspace centre; ``v_base = speed · d``;
    * rotation segment k (``k · rot_period ≤ t``): angle about each axis ``±u · rot_max`` (uniforms
      0–2 of ``(key, MOTION_ROTATION, k)`` for u, 3–5 for the signs; x, y zero if planar);
      ``w = angle / rot_period``;
    * spike k: starts at ``spike_at`` (off → on; velocity horizontal at angle ``2π u₁ − π``, speed
      ``U(spike_speed)`` from uniforms 1–2 of ``(key, MOTION_SPIKE, k)``), stops ``spike_duration``
      later (on → off; the gap to spike k+1 is ``U(spike_interval)`` from uniform 0 of
      ``(key, MOTION_SPIKE, k + 1)``).  One switch per step, so a spike lasts at least one step.

    ``at_reset``: time 0 of a fresh episode: rotation segment 0 and the gap before spike 0 only.
    ``lower``, ``upper`` (N, 3): each env's motion box.
    """
    u = np.empty(6)
    z = np.empty(3)
    s_dir, s_rot, s_spike = _S_DIRECTION, _S_ROTATION, _S_SPIKE
    for r in range(rows.shape[0]):
        e = rows[r]
        cx, cy = 0.5 * (lower[e, 0] + upper[e, 0]), 0.5 * (lower[e, 1] + upper[e, 1])
        cz = 0.5 * (lower[e, 2] + upper[e, 2])
        te = t[e] + EVENT_TIME_EPS
        k0 = key[e]
        # direction changes (random pattern): the last one due wins (several only if dt > period)
        if dir_period[e] > 0.0 and not at_reset and next_dir[e] * dir_period[e] <= te:
            k = next_dir[e]
            while (k + 1) * dir_period[e] <= te:
                k += 1
            next_dir[e] = k + 1
            kr.normal_into(k0, s_dir, np.uint64(k), z)
            if planar[e]:
                z[2] = 0.0
            nz = math.sqrt(z[0] * z[0] + z[1] * z[1] + z[2] * z[2]) + 1e-12
            c0, c1, c2 = cx - p[e, 0], cy - p[e, 1], (0.0 if planar[e] else cz - p[e, 2])
            nc = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2) + 1e-12
            d0, d1, d2 = z[0] / nz + 0.5 * c0 / nc, z[1] / nz + 0.5 * c1 / nc, z[2] / nz + 0.5 * c2 / nc
            nd = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) + 1e-12
            v_base[e, 0], v_base[e, 1], v_base[e, 2] = speed[e] * d0 / nd, speed[e] * d1 / nd, speed[e] * d2 / nd
        # rotation segments
        if rot_max[e] > 0.0 and next_rot[e] * rot_period[e] <= te:
            k = next_rot[e]
            while (k + 1) * rot_period[e] <= te:
                k += 1
            next_rot[e] = k + 1
            kr.uniform_into(k0, s_rot, np.uint64(k), u)
            for i in range(3):
                a = u[i] * rot_max[e] * (-1.0 if u[3 + i] < 0.5 else 1.0)
                w[e, i] = 0.0 if (planar[e] and i < 2) else a / rot_period[e]
        # spikes (disruptive pattern)
        dur = spike_cfg[e, 2]
        if dur <= 0.0:
            continue
        if at_reset:
            spike_k[e] = 0
            gap = kr.uniform1(k0, s_spike, np.uint64(0), 0)
            spike_at[e] = spike_cfg[e, 3] + gap * (spike_cfg[e, 4] - spike_cfg[e, 3])
            spike_on[e] = False
        elif spike_on[e]:
            if spike_at[e] <= te:  # stop spike k, schedule k + 1
                spike_on[e] = False
                k = spike_k[e] + 1
                spike_k[e] = k
                gap = kr.uniform1(k0, s_spike, np.uint64(k), 0)
                spike_at[e] += spike_cfg[e, 3] + gap * (spike_cfg[e, 4] - spike_cfg[e, 3])
        elif spike_at[e] <= te:  # start spike k
            kr.uniform_into(k0, s_spike, np.uint64(spike_k[e]), u)
            ang = 2.0 * math.pi * u[1] - math.pi
            sp = spike_cfg[e, 0] + u[2] * (spike_cfg[e, 1] - spike_cfg[e, 0])
            v_world[e, 0], v_world[e, 1], v_world[e, 2] = sp * math.cos(ang), sp * math.sin(ang), 0.0
            spike_on[e] = True
            spike_at[e] += dur


@njit
def _integrate(p, v_world, v_base, spike_on, w, q, lower, upper, dt, moving):
    """One motion step per env (new arrays): ``v`` = spike velocity if ``spike_on`` else the regular
    one; ``p ← p + v dt`` reflected at the env's box ``[lower[e], upper[e]]`` (N, 3) (the normal velocity
    component flips, for the regular velocity too unless spiking); ``q ← normalize(exp(w dt) ⊗ q)``.  Envs
    with ``moving[e]`` False are copied unchanged."""
    n = p.shape[0]
    p2, vw2, vb2, q2 = p.copy(), v_world.copy(), v_base.copy(), q.copy()
    dq = np.empty(4)
    for e in range(n):
        if not moving[e]:
            continue
        for i in range(3):
            v = v_world[e, i] if spike_on[e] else v_base[e, i]
            x = p[e, i] + v * dt
            lo, hi = lower[e, i], upper[e, i]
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
