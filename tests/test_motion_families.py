"""The closed-form motion families (arc, sinusoid, conveyor, B-spline, spin): shapes, speeds, keys."""

import numpy as np
import pytest

from karl.errors import ConfigError
from karl.geometry import quat_conj, quat_mul, quat_to_rotvec
from karl.sim import keyed_random as kr
from karl.sim import motion_families as mf
from karl.sim.config import MotionConfig, get_motion, get_workspace
from karl.sim.motion import ObjectMotion

N = 300
DT = 0.1
FAMILIES = ("arc", "sinusoid", "conveyor", "bspline", "spin")


def _run(name: str, seconds: float = 20.0, workspace: str = "W_EARL", dt: float = DT, keys=None, n: int = N):
    m = ObjectMotion(n, get_workspace(workspace), rest_height=0.05)
    keys = kr.episode_keys(7, 0, np.arange(n)) if keys is None else keys
    m.reset_keyed(np.arange(n), [get_motion(name)], np.zeros(n, int), keys)
    P, Q, V = [m.p_world_obj.copy()], [m.q_world_obj.copy()], [m.v_world.copy()]
    for _ in range(int(round(seconds / dt))):
        m.step(dt)
        P.append(m.p_world_obj.copy())
        Q.append(m.q_world_obj.copy())
        V.append(m.v_world.copy())
    return m, np.array(P), np.array(Q), np.array(V)


@pytest.mark.parametrize("name", FAMILIES)
@pytest.mark.parametrize("workspace", ["W_EARL", "W_A", "W_KARL"])
def test_every_family_stays_in_the_workspace_and_within_its_speed(name, workspace):
    m, P, Q, V = _run(name, 20.0, workspace)
    assert np.all(P >= m.lower - 1e-9) and np.all(P <= m.upper + 1e-9)
    step_speed = np.linalg.norm(np.diff(P, axis=0), axis=2) / DT
    cfg = get_motion(name)
    bound = {"sinusoid": cfg.speed[1] + 2 * np.pi * cfg.frequency[1] * cfg.amplitude[1],
             "conveyor": cfg.speed[1] * (1 + cfg.speed_variation), "bspline": 1.15 * cfg.speed[1]}.get(name, cfg.speed[1])
    assert step_speed.max() <= bound + 1e-6
    assert np.allclose(np.linalg.norm(Q, axis=2), 1.0)
    # the reported velocity is the path's: it matches the motion over the step
    mid = 0.5 * (V[1:] + V[:-1])
    assert np.median(np.linalg.norm(mid - np.diff(P, axis=0) / DT, axis=2)) < 0.01


def test_arc_circles_the_robot_base_and_turns_with_it():
    _, P, Q, _ = _run("arc", 10.0)
    r = np.linalg.norm(P[..., :2], axis=2)
    assert np.allclose(r, r[0], atol=1e-9)  # constant radius about the base's z axis
    assert np.allclose(P[..., 2], P[0, :, 2])
    theta = np.unwrap(np.arctan2(P[..., 1], P[..., 0]), axis=0)
    yaw = np.unwrap(2 * np.arctan2(Q[..., 3], Q[..., 0]), axis=0)
    assert np.allclose(yaw - yaw[0], theta - theta[0], atol=1e-6)  # a turntable
    tangential = np.abs(np.diff(theta, axis=0)) * r[1:] / DT
    lo, hi = get_motion("arc").speed
    assert np.median(tangential) > lo - 1e-9 and tangential.max() <= hi + 1e-6


def test_sinusoid_oscillates_across_a_line():
    m, P, _, _ = _run("sinusoid", 20.0)
    par = m.path
    along = np.einsum("tkd,kd->tk", P - par[:, 1:4], par[:, 4:7])
    lateral = P - par[:, 1:4] - along[..., None] * par[:, 4:7]
    amp = np.linalg.norm(lateral, axis=2).max(axis=0)
    assert np.all(amp <= par[:, 13] + 1e-9)
    assert np.mean(amp > 0.8 * par[:, 13]) > 0.5  # most envs go through a crest in 20 s
    lo, hi = get_motion("sinusoid").amplitude
    assert par[:, 13].max() <= hi and np.quantile(par[:, 13], 0.1) >= lo - 1e-9


def test_conveyor_runs_on_a_straight_level_line_with_varying_speed():
    m, P, _, _ = _run("conveyor", 20.0)
    d = m.path[:, 4:7]
    off = P - m.path[:, 1:4]
    across = off - np.einsum("tkd,kd->tk", off, d)[..., None] * d
    assert np.abs(across).max() < 1e-9 and np.allclose(P[..., 2], P[0, :, 2])
    speed = np.linalg.norm(np.diff(P, axis=0), axis=2) / DT
    ratio = speed.max(axis=0) / np.maximum(speed.min(axis=0), 1e-9)
    assert np.median(ratio) > 1.5  # ±50 % around the mean


def test_bspline_passes_its_waypoints_at_an_even_speed():
    cfg = get_motion("bspline")
    ws = get_workspace("W_EARL")
    m = ObjectMotion(50, ws, rest_height=0.05)
    keys = kr.episode_keys(2, 0, np.arange(50))
    par = mf.draw(cfg, keys, m.lower, m.upper)
    M = cfg.waypoints
    ctrl = par[:, 8 : 8 + 3 * M].reshape(50, M, 3)
    knots = mf._bspline_points(ctrl, np.tile(np.arange(M, dtype=float), (50, 1)))
    W = kr.uniform(keys, 1, kr.Stream.MOTION_FAMILY, 3 * mf.MAX_WAYPOINTS)[:, : 3 * M].reshape(50, M, 3)
    expected = m.lower + (mf.WAYPOINT_INSET + (1 - 2 * mf.WAYPOINT_INSET) * W) * (m.upper - m.lower)
    assert np.allclose(knots, expected, atol=1e-9)
    _, P, _, _ = _run("bspline", 20.0)
    speed = np.linalg.norm(np.diff(P, axis=0), axis=2) / DT
    target = np.median(speed, axis=0)
    assert np.median(np.abs(speed - target) / np.maximum(target, 1e-9)) < 0.05


def test_spin_rotates_in_place_about_z_at_its_rate():
    _, P, Q, V = _run("spin", 5.0)
    assert np.allclose(P, P[0]) and np.abs(V).max() < 1e-9
    rv = quat_to_rotvec(quat_mul(Q[1], quat_conj(Q[0])))
    assert np.abs(rv[:, :2]).max() < 1e-9
    rate = np.degrees(np.abs(rv[:, 2])) / DT
    lo, hi = get_motion("spin").spin_rate_deg
    assert rate.min() >= lo - 1e-6 and rate.max() <= hi + 1e-6


@pytest.mark.parametrize("name", FAMILIES)
def test_an_episode_depends_on_its_key_only(name):
    keys = kr.episode_keys(5, 1, np.arange(40))
    _, P, Q, _ = _run(name, 4.0, keys=keys, n=40)
    # the same episodes in other slots of a bigger batch, at half the control period
    order = np.arange(80)[::-1]
    big = np.concatenate([kr.episode_keys(9, 9, np.arange(40)), keys])[order]
    _, P2, Q2, _ = _run(name, 4.0, keys=big, n=80, dt=DT / 2)
    slot = np.argsort(order)[40:]
    assert np.allclose(P2[::2][:, slot], P, atol=1e-9) and np.allclose(Q2[::2][:, slot], Q, atol=1e-9)
    _, P3, _, _ = _run(name, 4.0, keys=kr.episode_keys(6, 1, np.arange(40)), n=40)
    assert not np.allclose(P3, P) or name == "spin"


def test_a_mixed_batch_keeps_each_family_on_its_own_rows():
    names = ["linear", "arc", "spin", "bspline"]
    m = ObjectMotion(40, get_workspace("W_KARL"), rest_height=0.05)
    which = np.arange(40) % 4
    m.reset_keyed(np.arange(40), [get_motion(x) for x in names], which, kr.episode_keys(0, 0, np.arange(40)))
    assert [mf.FAMILIES[c] for c in m.family[:4]] == ["bounce", "arc", "spin", "bspline"]
    p0 = m.p_world_obj.copy()
    for _ in range(20):
        m.step(DT)
    moved = np.linalg.norm(m.p_world_obj - p0, axis=1)
    assert moved[which == 2].max() < 1e-12 and moved[which == 1].min() > 0.0


def test_paused_family_rows_keep_their_pose():
    m = ObjectMotion(10, get_workspace("W_EARL"), rest_height=0.05)
    m.reset_keyed(np.arange(10), [get_motion("arc")], np.zeros(10, int), kr.episode_keys(0, 0, np.arange(10)))
    paused = np.arange(10) < 5
    before = m.p_world_obj.copy()
    for _ in range(10):
        m.step(DT, paused=paused)
    assert np.array_equal(m.p_world_obj[paused], before[paused]) and np.all(m.t[paused] == 0)
    assert np.all(np.linalg.norm(m.p_world_obj[~paused] - before[~paused], axis=1) > 0)


def test_family_settings_are_checked():
    base = dict(name="x", description="", speed=(0.0, 0.05), rotation_deg=0.0, planar=True)
    from karl.config import from_dict

    with pytest.raises(Exception, match="motion family"):
        from_dict(MotionConfig, {**base, "family": "zigzag"})
    with pytest.raises(ConfigError, match="waypoints"):
        from_dict(MotionConfig, {**base, "family": "bspline", "waypoints": 12})
    with pytest.raises(ConfigError, match="bounce family"):
        from_dict(MotionConfig, {**base, "family": "arc", "rotation_deg": 10.0})
    with pytest.raises(ConfigError, match="speed_variation"):
        from_dict(MotionConfig, {**base, "family": "conveyor", "speed_variation": 2.0, "speed_period": [1.0, 2.0]})


def test_the_env_runs_every_family():
    from karl.task.config import load_env_config
    from karl.task.env import BatchedEnv

    cfg = load_env_config().replace(motions={name: 1.0 for name in FAMILIES}, workspace="W_KARL")
    env = BatchedEnv(10, cfg, seed=0)
    try:
        assert set(mf.FAMILIES[c] for c in env.motion.family) <= set(FAMILIES)
        for _ in range(5):
            r = env.step(np.zeros((10, 7)))
        assert np.isfinite(r.obs).all()
        assert np.allclose(env.T_world_obj_true[:, :3, 3], env.motion.p_world_obj)
    finally:
        env.close()
