"""Counter-based random numbers: each draw is a pure function of (episode key, stream, counter, slot).

An episode's random numbers (start pose, motion, blackout schedule, perception noise, registration
outcomes) must not depend on which env slot runs it, what the other episodes do or the control rate,
so that every method meets the same episodes.  A shared generator cannot give that; a hash can:

    key     = mix(seed, row, episode)                  (:func:`episode_keys`)
    x       = mix(key, stream, counter, slot)           64 random bits
    uniform = (x >> 11) · 2⁻⁵³                          in [0, 1)
    normal  = Box–Muller on two uniforms

``mix`` chains SplitMix64's finaliser (Steele, Lea & Flood 2014), whose output passes BigCrush for
consecutive inputs.  ``stream`` names the purpose (start, motion, noise, …) and ``counter`` the
event within it (a step number, an attempt number), so adding a new purpose never shifts the others.
"""

from __future__ import annotations

import math

import numpy as np

from karl.geometry.jit import njit, njit_helper

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


@njit_helper
def _splitmix(x):
    x = (x + np.uint64(0x9E3779B97F4A7C15))
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


@njit_helper
def _mix4(key, a, b, c):
    x = _splitmix(key ^ _splitmix(np.uint64(a)))
    x = _splitmix(x ^ _splitmix(np.uint64(b) + np.uint64(0x632BE59BD9B4E019)))
    return _splitmix(x ^ _splitmix(np.uint64(c) + np.uint64(0x85157AF5)))


@njit
def _keys(seed, row, episodes, out):
    s = _splitmix(np.uint64(seed))
    for i in range(episodes.shape[0]):
        out[i] = _mix4(s, np.uint64(row), np.uint64(episodes[i]), np.uint64(0))
    return out


@njit
def _uniform(keys, counters, stream, m, out):
    for i in range(keys.shape[0]):
        for j in range(m):
            x = _mix4(keys[i], np.uint64(stream), np.uint64(counters[i]), np.uint64(j))
            out[i, j] = float(x >> np.uint64(11)) * (1.0 / 9007199254740992.0)
    return out


@njit
def _normal(keys, counters, stream, m, out):
    for i in range(keys.shape[0]):
        for j in range(m):
            x1 = _mix4(keys[i], np.uint64(stream), np.uint64(counters[i]), np.uint64(2 * j))
            x2 = _mix4(keys[i], np.uint64(stream), np.uint64(counters[i]), np.uint64(2 * j + 1))
            u1 = (float(x1 >> np.uint64(11)) + 1.0) * (1.0 / 9007199254740993.0)  # (0, 1]
            u2 = float(x2 >> np.uint64(11)) * (1.0 / 9007199254740992.0)
            out[i, j] = math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)
    return out


def episode_keys(seed: int, row: int, episodes: np.ndarray | int) -> np.ndarray:
    """(K,) uint64 keys of episodes ``episodes`` of ``(seed, row)`` (seed, row, episode ≥ 0)."""
    ep = np.atleast_1d(np.asarray(episodes, np.int64))
    if seed < 0 or row < 0 or (ep < 0).any():
        raise ValueError("seed, row and episode numbers must be ≥ 0")
    return _keys(np.uint64(seed), np.uint64(row), ep.astype(np.uint64), np.empty(ep.size, np.uint64))


def _counters(keys: np.ndarray, counter) -> np.ndarray:
    c = np.asarray(counter, np.int64)
    if c.ndim == 0:
        c = np.full(keys.shape[0], int(c), np.int64)
    if c.shape != keys.shape or (c < 0).any():
        raise ValueError(f"counter must be a scalar or ({keys.shape[0]},) of integers ≥ 0")
    return c.astype(np.uint64)


def uniform(keys: np.ndarray, counter, stream: int, m: int) -> np.ndarray:
    """(K, m) uniforms in [0, 1): slot ``j`` of event ``counter`` (scalar or (K,)) of ``stream``."""
    keys = np.ascontiguousarray(keys, np.uint64)
    return _uniform(keys, _counters(keys, counter), np.uint64(stream), int(m), np.empty((keys.shape[0], int(m))))


def normal(keys: np.ndarray, counter, stream: int, m: int) -> np.ndarray:
    """(K, m) standard normals of event ``counter`` of ``stream`` (Box–Muller on two uniforms)."""
    keys = np.ascontiguousarray(keys, np.uint64)
    return _normal(keys, _counters(keys, counter), np.uint64(stream), int(m), np.empty((keys.shape[0], int(m))))


def generator(key: np.uint64 | int, stream: int) -> np.random.Generator:
    """A numpy generator for one episode's ``stream`` (for code that needs a ``Generator``)."""
    return np.random.default_rng([int(key) & 0xFFFFFFFF, int(key) >> 32, int(stream)])
