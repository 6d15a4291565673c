"""Counter-based random numbers: a draw is a pure function of (key, stream, counter, index).

A sequential generator (``np.random.Generator``) shared by N envs makes an episode's random
events depend on everything else drawn before them: which slot the env runs in, how many envs
there are, when the others reset, the control rate.  Here every draw is a hash instead:

* ``key`` (uint64) names one episode: :func:`episode_key` ``(seed, row, episode)``;
* ``stream`` (small int, :class:`Stream`) names what the numbers are for (motion start, direction
  changes, oracle noise, ...), so adding a draw to one stream never shifts another;
* ``counter`` (int ≥ 0) numbers the event inside the stream (the k-th direction change, the
  t-th control step);
* ``index`` (0 ≤ i < size) numbers the values drawn for one event.

Hash: SplitMix64's finaliser ``mix(z) = z ⊕ (z ≫ 31)`` after the two multiply–xorshift rounds
(Steele, Lea & Flood 2014, the seeding function of Java's ``SplittableRandom`` and of numpy's
``SeedSequence``-free generators), chained as
``base = mix(mix(key ⊕ mix(stream + C_s)) + counter · γ)`` and ``x_i = mix(base + (i + 1) · γ)``
with the golden-ratio increment γ = 0x9E3779B97F4A7C15; ``uniform = (x ≫ 11) · 2⁻⁵³`` ∈ [0, 1).
:func:`normal` uses Box–Muller on pairs of uniforms of a salted base (so ``uniform`` and
``normal`` of the same (key, stream, counter) are independent); value i of a normal draw is the
cosine (i even) or sine (i odd) branch of pair ⌊i/2⌋, so it does not depend on ``size`` either.

All functions are batched over keys (N,) and compiled (numba); the ``*_into`` helpers are for
use inside other kernels.
"""

from __future__ import annotations

import math
from enum import IntEnum

import numpy as np

from karl.geometry.jit import njit, njit_helper

__all__ = ["Stream", "episode_key", "episode_keys", "generator", "normal", "normal_into", "uniform", "uniform1",
           "uniform_into"]


class Stream(IntEnum):
    """Stream numbers of karl's keyed draws: one per purpose, never reused for another.

    1–6 and 101 are the numbers :mod:`karl.task.env` uses as ``STREAM_*``.
    """

    #: Arm start pose (uniforms; counter 0) and the motion-pattern pick.
    START = 1
    #: Blackout: whether, start, duration (counter 0).
    BLACKOUT = 2
    #: Re-registration outcomes (counter = attempt).
    REGISTRATION = 3
    #: Stage-0 "near" object placement (counter 0).
    NEAR = 4
    #: Seed of :func:`generator` for code that needs a ``np.random.Generator`` (legacy motion reset).
    MOTION = 5
    #: Oracle pose noise: the AR(1) start (counter 0) and the innovation of control step t (counter t ≥ 1).
    NOISE = 6
    #: ObjectMotion reset: face, position, direction, speed, yaw, first spike gap (counter 0).
    MOTION_RESET = 11
    #: ObjectMotion direction change k (counter k ≥ 1, at time k · direction_change_period).
    MOTION_DIRECTION = 12
    #: ObjectMotion rotation segment k (counter k ≥ 0, from time k · rotation_period).
    MOTION_ROTATION = 13
    #: ObjectMotion spike k: its velocity, and the gap after it (counter k ≥ 0).
    MOTION_SPIKE = 14
    #: Closed-form motion families (:mod:`karl.sim.motion_families`): the path's numbers (counter 0)
    #: and the B-spline's waypoints (counter 1).
    MOTION_FAMILY = 15
    #: Arm start pose (normals; counter 0).
    START_NORMAL = 101


_GAMMA = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_C_STREAM = np.uint64(0xD1B54A32D192ED03)
_C_ROW = np.uint64(0x8CB92BA72F3D8DD7)
_C_EPISODE = np.uint64(0xA0761D6478BD642F)
_NORMAL_SALT = np.uint64(0xE7037ED1A0B428DB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
_TWO_M53 = 1.0 / 9007199254740992.0  # 2⁻⁵³
_TWO_PI = 2.0 * math.pi


@njit_helper
def _mix(z):
    """SplitMix64 finaliser (a bijection of uint64)."""
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


@njit_helper
def _base(key, stream, counter):
    """Per-event hash of (key, stream, counter), all uint64."""
    return _mix(_mix(key ^ _mix(stream + _C_STREAM)) + counter * _GAMMA)


@njit_helper
def _unit(x):
    """uint64 → float in [0, 1) from its top 53 bits."""
    return float(x >> _S11) * _TWO_M53


@njit_helper
def uniform_into(key, stream, counter, out):
    """``out[i] = U[0, 1)`` for ``i < len(out)`` from (key, stream, counter) (uint64 scalars)."""
    b = _base(key, stream, counter)
    for i in range(out.shape[0]):
        out[i] = _unit(_mix(b + np.uint64(i + 1) * _GAMMA))


@njit_helper
def uniform1(key, stream, counter, i):
    """Value ``i`` of :func:`uniform_into` alone."""
    return _unit(_mix(_base(key, stream, counter) + np.uint64(i + 1) * _GAMMA))


@njit_helper
def normal_into(key, stream, counter, out):
    """``out[i] = N(0, 1)`` (Box–Muller; value i = cos (even i) / sin (odd i) branch of pair i // 2)."""
    b = _base(key, stream, counter) ^ _NORMAL_SALT
    n = out.shape[0]
    for p in range((n + 1) // 2):
        u1 = _unit(_mix(b + np.uint64(2 * p + 1) * _GAMMA))
        u2 = _unit(_mix(b + np.uint64(2 * p + 2) * _GAMMA))
        r = math.sqrt(-2.0 * math.log(1.0 - u1))  # 1 − u1 ∈ (0, 1]: finite
        out[2 * p] = r * math.cos(_TWO_PI * u2)
        if 2 * p + 1 < n:
            out[2 * p + 1] = r * math.sin(_TWO_PI * u2)


@njit
def _uniform_kernel(keys, counters, stream, m, out):
    for e in range(keys.shape[0]):
        uniform_into(keys[e], stream, counters[e], out[e])


@njit
def _normal_kernel(keys, counters, stream, m, out):
    for e in range(keys.shape[0]):
        normal_into(keys[e], stream, counters[e], out[e])


@njit
def _episode_keys_kernel(seed, rows, episodes, out):
    s = _mix(seed + _GAMMA)
    for e in range(rows.shape[0]):
        out[e] = _mix(_mix(s ^ _mix(rows[e] + _C_ROW)) ^ _mix(episodes[e] + _C_EPISODE))


def _u64(x, what: str) -> np.ndarray:
    """Non-negative integers (Python or numpy) → uint64 array."""
    a = np.asarray(x)
    if a.dtype == np.uint64:
        return a
    if a.dtype.kind not in "iu" and not (a.dtype == object and all(isinstance(v, int) for v in a.ravel())):
        raise TypeError(f"{what} must be integers, got {a.dtype}")
    if (a.dtype == object or a.dtype.kind == "i") and (a < 0).any():
        raise ValueError(f"{what} must be ≥ 0")
    return a.astype(np.uint64)


def episode_keys(seed: int, row, episodes) -> np.ndarray:
    """Keys (K,) uint64 of episodes ``episodes`` (scalar or (K,)) of env row(s) ``row`` (scalar or
    (K,)) under ``seed`` (all integers ≥ 0).

    Distinct (seed, row, episode) triples give unrelated keys.  An env that numbers its episodes
    (per row, or across its slots in reset order) meets the same episodes for the same seed
    whatever the batch size or slot; an evaluation that must not depend on the env at all uses
    ``row`` = a fixed id.
    """
    if int(seed) < 0:
        raise ValueError("seed must be ≥ 0")
    rows, eps = np.broadcast_arrays(_u64(row, "rows"), _u64(episodes, "episodes"))
    rows, eps = np.array(rows, np.uint64).reshape(-1), np.array(eps, np.uint64).reshape(-1)  # own, writeable
    out = np.empty(rows.shape[0], np.uint64)
    _episode_keys_kernel(np.uint64(int(seed)), rows, eps, out)
    return out


def episode_key(seed: int, row: int, episode: int) -> np.uint64:
    """The key of one episode (see :func:`episode_keys`)."""
    return episode_keys(seed, row, episode)[0]


def _draw(kernel, keys, counter, stream, size):
    keys = np.ascontiguousarray(_u64(keys, "keys")).reshape(-1)
    c = _u64(counter, "counters")
    if c.ndim == 0:
        counters = np.full(keys.shape, c, np.uint64)
    elif c.shape != keys.shape:
        raise ValueError(f"counter must be a scalar or ({keys.shape[0]},), got {c.shape}")
    else:  # own, writeable and contiguous: the kernels compile for one array type only
        counters = c.copy() if c is counter or not (c.flags.writeable and c.flags.c_contiguous) else c
    shape = (int(size),) if isinstance(size, (int, np.integer)) else tuple(int(v) for v in size)
    m = math.prod(shape)
    out = np.empty((keys.shape[0], m))
    kernel(keys, counters, np.uint64(int(stream)), m, out)
    return out.reshape((keys.shape[0], *shape))


def uniform(keys, counter, stream: int, size: int | tuple[int, ...] = ()) -> np.ndarray:
    """U[0, 1) draws (K, *size): row i depends only on ``(keys[i], stream, counter[i])``.

    ``keys`` (K,) uint64; ``counter`` (K,) or a scalar (integers ≥ 0); ``stream`` an int
    (:class:`Stream`); value j of a row does not depend on ``size``.
    """
    return _draw(_uniform_kernel, keys, counter, stream, size)


def normal(keys, counter, stream: int, size: int | tuple[int, ...] = ()) -> np.ndarray:
    """N(0, 1) draws (K, *size) (Box–Muller), independent of :func:`uniform`'s for the same arguments."""
    return _draw(_normal_kernel, keys, counter, stream, size)


def generator(key: np.uint64 | int, stream: int) -> np.random.Generator:
    """A numpy generator for one episode's ``stream`` (for code that needs a ``Generator``)."""
    key = int(key)
    return np.random.default_rng([key & 0xFFFFFFFF, key >> 32, int(stream)])
