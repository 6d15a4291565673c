"""Object trajectories from a file: ``--trajectory FILE.csv`` (any tool's CSV with the right header).

Format: one header row naming at least the columns ``t, x, y, z, qw, qx, qy, qz`` (any order, any
case, surrounding spaces ignored; other columns are ignored), then one row per sample:

* ``t``: time in seconds, strictly increasing (need not start at 0: the episode starts at the
  first row);
* ``x, y, z``: the object's reference point ``p_world_obj`` in metres, world frame (robot base at
  the origin, x forward, z up, the table top at z = 0);
* ``qw, qx, qy, qz``: its orientation ``q_world_obj`` (scalar first, as MuJoCo), unit length within
  ``[trajectory] quat_tolerance`` of ``motions.toml`` (then normalised).

The delimiter may be a comma, semicolon or tab; lines starting with ``#`` are comments.  Every
sample must lie in the UR5e's reachable space, approximated by ``[trajectory]`` of ``motions.toml``
(within ``max_reach`` of the shoulder, outside the column of ``min_radius`` about the base axis,
at or above ``min_z``); the straight path between two samples must not cut through that column either.
Whatever is wrong is a :class:`TrajectoryFileError` of one line naming the file and the line.

Between samples the pose is interpolated at the control rate: linearly for the position, by
slerp for the orientation; after the last sample the object rests at the last pose.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from karl.errors import KarlError

#: The columns a trajectory file must have (header names).
COLUMNS = ("t", "x", "y", "z", "qw", "qx", "qy", "qz")


class TrajectoryFileError(KarlError):
    """A trajectory file is missing, malformed, or leaves the robot's reachable space."""


@dataclass(frozen=True)
class TrajectoryLimits:
    """``motions.toml [trajectory]``: what a trajectory file is checked against.

    Attributes:
        max_reach: m, largest distance of a sample from the UR5e's shoulder (the base frame's
            origin raised by the first DH offset) — the arm's 850 mm reach.
        min_radius: m, smallest horizontal distance from the base's z axis (the column above the
            base the arm cannot work in).
        min_z: m, lowest height of the reference point (world frame; the table top is 0).
        quat_tolerance: largest allowed ``| |q| − 1 |`` of a row's quaternion.
    """

    max_reach: float
    min_radius: float
    min_z: float
    quat_tolerance: float

    def validate(self) -> None:
        if not 0 < self.max_reach <= 2.0 or not 0 <= self.min_radius < self.max_reach:
            raise ValueError("trajectory: need 0 < max_reach ≤ 2 m and 0 ≤ min_radius < max_reach")
        if not 0 < self.quat_tolerance < 0.5:
            raise ValueError("trajectory: quat_tolerance must be in (0, 0.5)")


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A validated object trajectory (arrays over the S ≥ 2 samples); equal only to itself.

    Attributes:
        path: the file it was read from.
        t: (S,) s since the first sample (strictly increasing, ``t[0] = 0``).
        p_world_obj: (S, 3) m, world frame.
        q_world_obj: (S, 4) unit wxyz, each on the same hemisphere as the one before it (so slerp
            takes the short way).
        t_start: s, the file's first time stamp.
    """

    path: str
    t: np.ndarray
    p_world_obj: np.ndarray
    q_world_obj: np.ndarray
    t_start: float

    @property
    def duration(self) -> float:
        """s from the first to the last sample."""
        return float(self.t[-1])

    def pose(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(p_world_obj (k, 3), q_world_obj (k, 4))`` at times ``t`` (k,) s since the first sample.

        Linear in position and slerp in orientation between the two samples around each time;
        clamped to the first / last sample outside ``[0, duration]``.
        """
        t = np.clip(np.asarray(t, float).reshape(-1), 0.0, self.duration)
        i = np.clip(np.searchsorted(self.t, t, side="right") - 1, 0, self.t.size - 2)
        a = (t - self.t[i]) / (self.t[i + 1] - self.t[i])
        p = self.p_world_obj[i] + a[:, None] * (self.p_world_obj[i + 1] - self.p_world_obj[i])
        return p, slerp(self.q_world_obj[i], self.q_world_obj[i + 1], a)


def slerp(q0: np.ndarray, q1: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation of unit wxyz quaternions (k, 4) at fractions ``a`` (k,) in [0, 1].

    Takes the shorter arc (``q1`` is flipped when ``q0 · q1 < 0``); nearly equal rotations are
    interpolated linearly and renormalised.
    """
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    a = np.asarray(a, float)[:, None]
    dot = np.sum(q0 * q1, axis=1, keepdims=True)
    q1 = np.where(dot < 0.0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    s = np.sin(theta)
    near = s < 1e-6
    safe = np.where(near, 1.0, s)
    w0 = np.where(near, 1.0 - a, np.sin((1.0 - a) * theta) / safe)
    w1 = np.where(near, a, np.sin(a * theta) / safe)
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def load_trajectory(path: str | Path, limits: TrajectoryLimits | None = None) -> Trajectory:
    """Read and validate a trajectory file (module docstring); cached per file version."""
    p = Path(path).expanduser()
    try:
        st = p.stat()
    except OSError:
        raise TrajectoryFileError(f"trajectory file not found: {p}") from None
    if not p.is_file():
        raise TrajectoryFileError(f"trajectory {p} is not a file")
    if limits is None:
        from karl.sim.config import load_trajectory_limits

        limits = load_trajectory_limits()
    return _load_cached(str(p.resolve()), st.st_mtime_ns, st.st_size, limits)


@lru_cache(maxsize=64)
def _load_cached(path: str, _mtime_ns: int, _size: int, limits: TrajectoryLimits) -> Trajectory:
    name = Path(path).name
    lines, values = _read_rows(Path(path), name)
    t, p, q = values[:, 0], values[:, 1:4], values[:, 4:8]
    _check_samples(name, lines, t, p, q, limits)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    for k in range(1, q.shape[0]):  # one hemisphere along the path: slerp takes the short way
        if np.dot(q[k - 1], q[k]) < 0.0:
            q[k] = -q[k]
    for a in (t, p, q):
        a.setflags(write=False)
    t0 = float(t[0])
    rel = t - t0
    rel.setflags(write=False)
    return Trajectory(path, rel, np.ascontiguousarray(p), np.ascontiguousarray(q), t0)


def _read_rows(path: Path, name: str) -> tuple[list[int], np.ndarray]:
    """(file line of each sample, (S, 8) values in :data:`COLUMNS` order)."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as e:
        raise TrajectoryFileError(f"{name}: cannot read the file ({type(e).__name__}: {e})") from None
    numbered = [(i + 1, ln) for i, ln in enumerate(text.splitlines()) if ln.strip() and not ln.lstrip().startswith("#")]
    if not numbered:
        raise TrajectoryFileError(f"{name}: the file is empty (need a header row {','.join(COLUMNS)} and samples)")
    header_line, header = numbered[0]
    delimiter = max(",;\t", key=header.count)
    rows = list(csv.reader([ln for _, ln in numbered], delimiter=delimiter))
    names = [h.strip().lower() for h in rows[0]]
    missing = [c for c in COLUMNS if c not in names]
    if missing:
        raise TrajectoryFileError(
            f"{name} line {header_line}: missing column(s) {', '.join(missing)} in the header "
            f"(found: {', '.join(n for n in names if n) or 'none'}; need {','.join(COLUMNS)})")
    col = [names.index(c) for c in COLUMNS]
    if len(rows) < 3:
        raise TrajectoryFileError(f"{name}: {len(rows) - 1} sample(s); a trajectory needs at least 2")
    values = np.empty((len(rows) - 1, len(COLUMNS)))
    for r, row in enumerate(rows[1:]):
        line = numbered[r + 1][0]
        for j, c in enumerate(col):
            if c >= len(row):
                raise TrajectoryFileError(f"{name} line {line}: no value in column {COLUMNS[j]!r} "
                                          f"({len(row)} value(s), the header has {len(names)})")
            cell = row[c].strip()
            try:
                v = float(cell)
            except ValueError:
                raise TrajectoryFileError(
                    f"{name} line {line}: column {COLUMNS[j]!r} is not a number ({cell!r})") from None
            if not math.isfinite(v):
                raise TrajectoryFileError(f"{name} line {line}: column {COLUMNS[j]!r} is not finite ({cell})")
            values[r, j] = v
    return [ln for ln, _ in numbered[1:]], values


def _check_samples(name: str, lines: list[int], t: np.ndarray, p: np.ndarray, q: np.ndarray,
                   limits: TrajectoryLimits) -> None:
    """Monotonic time, unit quaternions and the reachable space (module docstring)."""
    from karl.sim.config import load_robot_config
    from karl.sim.kinematics import UR5E_DH_D

    bad = np.flatnonzero(np.diff(t) <= 0.0)
    if bad.size:
        k = int(bad[0]) + 1
        raise TrajectoryFileError(f"{name} line {lines[k]}: time {t[k]:g} s does not come after the previous "
                                  f"row's {t[k - 1]:g} s (t must increase strictly)")
    norm = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(np.abs(norm - 1.0) > limits.quat_tolerance)
    if bad.size:
        k = int(bad[0])
        raise TrajectoryFileError(f"{name} line {lines[k]}: quaternion (qw, qx, qy, qz) has length {norm[k]:.4f}, "
                                  f"not 1 (tolerance {limits.quat_tolerance:g})")
    base = np.asarray(load_robot_config().arm.base_pos, float)
    shoulder = base + np.array([0.0, 0.0, UR5E_DH_D[0]])
    where = lambda k: f"{name} line {lines[k]}: position ({p[k, 0]:.3f}, {p[k, 1]:.3f}, {p[k, 2]:.3f}) m"  # noqa: E731
    reach = np.linalg.norm(p - shoulder, axis=1)
    bad = np.flatnonzero(reach > limits.max_reach)
    if bad.size:
        k = int(bad[0])
        raise TrajectoryFileError(f"{where(k)} is out of the UR5e's reach ({reach[k]:.3f} m from the shoulder "
                                  f"> {limits.max_reach:g} m)")
    bad = np.flatnonzero(p[:, 2] < limits.min_z)
    if bad.size:
        k = int(bad[0])
        raise TrajectoryFileError(f"{where(k)} is below the table (z < {limits.min_z:g} m)")
    r_xy = np.linalg.norm(p[:, :2] - base[:2], axis=1)
    bad = np.flatnonzero(r_xy < limits.min_radius)
    if bad.size:
        k = int(bad[0])
        raise TrajectoryFileError(f"{where(k)} is {r_xy[k]:.3f} m from the robot base's axis (the arm cannot work "
                                  f"closer than {limits.min_radius:g} m)")
    # closest horizontal approach of each segment to the base axis (its ends are outside, checked above)
    a, d = p[:-1, :2] - base[:2], np.diff(p[:, :2], axis=0)
    dd = np.sum(d * d, axis=1)
    s = np.clip(-np.sum(a * d, axis=1) / np.where(dd > 0, dd, 1.0), 0.0, 1.0)
    r = np.linalg.norm(a + s[:, None] * d, axis=1)
    bad = np.flatnonzero(r < limits.min_radius)
    if bad.size:
        k = int(bad[0])
        raise TrajectoryFileError(
            f"{name} lines {lines[k]}–{lines[k + 1]}: the path between them passes {r[k]:.3f} m from the robot "
            f"base's axis (the arm cannot work closer than {limits.min_radius:g} m)")


#: m a trajectory's reference point may dip below an object's resting height (rounding in files).
CLEARANCE_TOLERANCE = 0.005


def check_clearance(traj: Trajectory, rest_height: float, object_name: str) -> None:
    """Fail (one line) where the trajectory would put ``object_name``'s reference point more than
    :data:`CLEARANCE_TOLERANCE` below its resting height ``rest_height`` (m above the table): the
    object would sit inside the table."""
    low = np.flatnonzero(traj.p_world_obj[:, 2] < rest_height - CLEARANCE_TOLERANCE)
    if low.size:
        k = int(low[0])
        raise TrajectoryFileError(
            f"{Path(traj.path).name}: at t = {traj.t_start + traj.t[k]:g} s, z = {traj.p_world_obj[k, 2]:.3f} m is below "
            f"the {object_name}'s resting height {rest_height:.3f} m (the object would be inside the table)")


def trajectory_motion(path: str | Path):
    """The :class:`~karl.sim.config.MotionConfig` of the trajectory family for file ``path``."""
    from karl.sim.config import MotionConfig

    return MotionConfig(name=f"trajectory:{Path(path).name}", description=f"samples of {path}", speed=(0.0, 0.0),
                        rotation_deg=0.0, planar=False, family="trajectory", trajectory_file=str(path))
