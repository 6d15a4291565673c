"""Counter-based random numbers and the keyed paths of ObjectMotion and OracleNoise."""

import numpy as np
import pytest

from karl.perception.oracle import OracleNoise
from karl.sim import keyed_random as kr
from karl.sim.config import get_motion, get_workspace
from karl.sim.motion import ObjectMotion

PATTERNS = ["linear", "random", "disruptive", "random_se2", "linear_fast"]


# ----------------------------------------------------------------------------- generator
def test_uniform_and_normal_moments_over_1e5_draws():
    keys = kr.episode_keys(1, 0, np.arange(100_000))
    u = kr.uniform(keys, 3, kr.Stream.START, 4)
    assert u.shape == (100_000, 4) and u.min() >= 0.0 and u.max() < 1.0
    assert np.allclose(u.mean(axis=0), 0.5, atol=0.005)  # σ of the mean ≈ 0.0009
    assert np.allclose(u.var(axis=0), 1 / 12, rtol=0.02)
    assert np.abs(np.corrcoef(u.T) - np.eye(4)).max() < 0.02
    z = kr.normal(keys, 3, kr.Stream.START, 5)
    assert np.allclose(z.mean(axis=0), 0.0, atol=0.015) and np.allclose(z.var(axis=0), 1.0, rtol=0.03)
    assert np.mean(np.abs(z) > 1.96) == pytest.approx(0.05, abs=0.003)
    # uniform and normal of the same (key, stream, counter) are independent
    assert abs(np.corrcoef(u[:, 0], z[:, 0])[0, 1]) < 0.02


def test_a_draw_depends_only_on_key_stream_counter_and_index():
    keys = kr.episode_keys(7, 0, np.arange(50))
    a = kr.uniform(keys, 2, 11, 6)
    # other batch composition, order and size
    perm = np.random.default_rng(0).permutation(50)
    b = kr.uniform(np.concatenate([keys[perm], kr.episode_keys(8, 0, np.arange(30))]), 2, 11, 3)
    assert np.array_equal(b[:50], a[perm, :3])
    # per-row counters
    c = kr.uniform(keys, np.full(50, 2), 11, 6)
    assert np.array_equal(a, c)
    assert kr.normal(keys, 0, 1, (2, 3)).shape == (50, 2, 3)
    assert np.array_equal(kr.normal(keys, 0, 1, 5)[:, :4], kr.normal(keys, 0, 1, 4))


def test_different_keys_streams_and_counters_differ():
    keys = kr.episode_keys(7, 0, np.arange(1000))
    assert len(np.unique(keys)) == 1000
    assert len(np.intersect1d(keys, kr.episode_keys(7, 1, np.arange(1000)))) == 0
    assert len(np.intersect1d(keys, kr.episode_keys(8, 0, np.arange(1000)))) == 0
    base = kr.uniform(keys, 0, 1, 2)
    for other in (kr.uniform(keys, 1, 1, 2), kr.uniform(keys, 0, 2, 2), kr.uniform(keys[::-1], 0, 1, 2)):
        assert np.mean(base == other) < 1e-3
    assert kr.episode_key(7, 0, 5) == keys[5]


def test_bad_arguments_are_rejected():
    with pytest.raises(ValueError):
        kr.episode_keys(-1, 0, [0])
    with pytest.raises(ValueError):
        kr.episode_keys(1, 0, [-3])
    with pytest.raises(ValueError, match="counter"):
        kr.uniform(kr.episode_keys(1, 0, np.arange(3)), np.arange(2), 1, 2)


# ----------------------------------------------------------------------------- ObjectMotion
def _keyed_run(n, slots, keys, which, dt, seconds, workspace="W_EARL", paused=None):
    ws = get_workspace(workspace)
    m = ObjectMotion(n, ws, rest_height=0.05)
    cfgs = [get_motion(p) for p in PATTERNS]
    # every slot runs some episode; ours go to ``slots``
    m.reset_keyed(np.arange(n), cfgs, np.arange(n) % len(cfgs), kr.episode_keys(99, 3, np.arange(n)))
    m.reset_keyed(slots, cfgs, which, keys)
    P, Q = [m.p_world_obj[slots].copy()], [m.q_world_obj[slots].copy()]
    for s in range(round(seconds / dt)):
        m.step(dt, paused=None if paused is None else paused(s, m))
        P.append(m.p_world_obj[slots].copy())
        Q.append(m.q_world_obj[slots].copy())
    return np.array(P), np.array(Q), m


def test_same_key_same_trajectory_in_any_slot_and_batch_size():
    keys = kr.episode_keys(5, 0, np.arange(10))
    which = np.arange(10) % len(PATTERNS)
    P1, Q1, _ = _keyed_run(10, np.arange(10), keys, which, 0.1, 15.0)
    slots = np.random.default_rng(1).choice(64, 10, replace=False)
    P2, Q2, _ = _keyed_run(64, slots, keys, which, 0.1, 15.0)
    assert np.array_equal(P1, P2) and np.array_equal(Q1, Q2)


def test_different_keys_give_different_motions():
    which = np.zeros(2, int) + PATTERNS.index("random")
    P, _, _ = _keyed_run(2, np.arange(2), kr.episode_keys(5, 0, [0, 1]), which, 0.1, 3.0)
    assert np.abs(P[:, 0] - P[:, 1]).max() > 0.01


@pytest.mark.parametrize("pattern", PATTERNS)
def test_10_hz_and_20_hz_agree_at_common_times(pattern):
    n = 64
    keys = kr.episode_keys(11, 0, np.arange(n))
    which = np.full(n, PATTERNS.index(pattern))
    P10, Q10, _ = _keyed_run(n, np.arange(n), keys, which, 0.1, 12.0)
    P20, Q20, _ = _keyed_run(n, np.arange(n), keys, which, 0.05, 12.0)
    err = np.linalg.norm(P10 - P20[::2], axis=2)  # (steps, n) m at t = 0, 0.1, 0.2, ...
    cfg = get_motion(pattern)
    vmax = max(cfg.speed[1], cfg.spike_speed[1])
    assert err.max() <= vmax * 0.1 + 1e-9  # speed · dt
    if not cfg.has_spikes:  # every event time lies on both grids: the same motion to rounding
        assert err.max() < 1e-9
        assert np.abs(np.abs(np.sum(Q10 * Q20[::2], axis=2)) - 1).max() < 1e-9


def test_keyed_motion_keeps_the_pattern_statistics():
    n = 2000
    keys = kr.episode_keys(3, 0, np.arange(n))
    P, _, m = _keyed_run(n, np.arange(n), keys, np.full(n, PATTERNS.index("linear_fast")), 0.1, 10.0)
    v = np.linalg.norm(np.diff(P, axis=0), axis=2) / 0.1
    assert v.max() <= 0.15 + 1e-9
    assert np.mean(v[0]) == pytest.approx(0.075, rel=0.08)
    assert np.all(P >= m.lower - 1e-9) and np.all(P <= m.upper + 1e-9)
    on_face = np.isclose(P[0], m.lower).any(axis=1) | np.isclose(P[0], m.upper).any(axis=1)
    assert on_face.all()
    Pd, _, _ = _keyed_run(500, np.arange(500), keys[:500], np.full(500, PATTERNS.index("disruptive")), 0.1, 12.0)
    vd = np.linalg.norm(np.diff(Pd, axis=0), axis=2) / 0.1
    assert np.mean(vd.max(axis=0) > 0.30 - 1e-9) > 0.95 and np.median(vd) <= 0.05 + 1e-9


def test_paused_envs_keep_pose_and_velocity_and_resume_on_schedule():
    n = 8
    keys = kr.episode_keys(2, 0, np.arange(n))
    which = np.full(n, PATTERNS.index("random"))
    pause = np.zeros(n, bool)
    pause[:4] = True

    def paused(s, m):
        return pause if 10 <= s < 25 else None

    P, Q, m = _keyed_run(n, np.arange(n), keys, which, 0.1, 4.0, paused=paused)
    # while paused (steps 10–24) rows 0–3 do not move at all; the others do
    assert np.all(P[11:26, :4] == P[10, :4]) and np.all(Q[11:26, :4] == Q[10, :4])
    assert np.abs(P[25, 4:] - P[10, 4:]).max() > 1e-3
    assert np.allclose(m.t[:4], 4.0 - 1.5) and np.allclose(m.t[4:], 4.0)
    # a paused episode continues exactly as an unpaused one shifted by the pause
    P0, _, _ = _keyed_run(n, np.arange(n), keys, which, 0.1, 2.5)
    assert np.allclose(P[25:, :4], P0[10:, :4], atol=1e-12)


def test_generator_reset_draws_keys_and_runs_the_keyed_path():
    ws = get_workspace("W_EARL")
    m = ObjectMotion(6, ws, rest_height=0.05)
    m.reset(np.arange(3), get_motion("random"), np.random.default_rng(0))
    m.reset_keyed(np.arange(3, 6), [get_motion("random")], np.zeros(3, int), kr.episode_keys(1, 0, np.arange(3)))
    assert m.keyed.all()
    for _ in range(30):
        m.step(0.1)
    assert np.all(m.p_world_obj >= m.lower - 1e-9) and np.all(m.p_world_obj <= m.upper + 1e-9)
    again = ObjectMotion(6, ws, rest_height=0.05)
    again.reset(np.arange(3), get_motion("random"), np.random.default_rng(0))  # same generator → same keys
    assert np.array_equal(again.key[:3], m.key[:3])


# ----------------------------------------------------------------------------- OracleNoise
def test_keyed_oracle_noise_is_per_episode_and_stationary():
    keys = kr.episode_keys(4, 0, np.arange(4))
    a = OracleNoise(4, np.random.default_rng(0))
    a.reset_keyed(np.arange(4), keys)
    A = np.array([a.sample().copy() for _ in range(5)])
    b = OracleNoise(9, np.random.default_rng(1))
    slots = np.array([8, 2, 5, 0])
    b.reset_keyed(slots, keys)
    B = np.array([b.sample()[slots].copy() for _ in range(5)])
    assert np.array_equal(A, B)
    # e_t = ρ e_{t−1} + √(1−ρ²) σ ε(key, NOISE, t)
    rho, sig = a.cfg.rho, a.sigma
    e0 = kr.normal(keys, 0, kr.Stream.NOISE, 6) * sig
    e1 = rho * e0 + np.sqrt(1 - rho * rho) * kr.normal(keys, 1, kr.Stream.NOISE, 6) * sig
    assert np.allclose(A[0], e1)
    # stationary σ over many keys
    big = OracleNoise(20000, np.random.default_rng(2))
    big.reset_keyed(np.arange(20000), kr.episode_keys(5, 0, np.arange(20000)))
    for _ in range(3):
        e = big.sample()
    assert np.allclose(e.std(axis=0), sig, rtol=0.05)
