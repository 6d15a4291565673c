"""Object motion patterns against the paper's speed and rotation specs, over many seeds."""

import numpy as np
import pytest

from karl.errors import UnknownNameError
from karl.geometry import quat_conj, quat_mul, quat_to_rotvec
from karl.sim.config import get_motion, get_workspace
from karl.sim.motion import ObjectMotion

N = 2000
DT = 0.1


def _run(name: str, seconds: float, workspace: str = "W_EARL", seed: int = 0):
    ws = get_workspace(workspace)
    m = ObjectMotion(N, ws, rest_height=0.05)
    rng = np.random.default_rng(seed)
    m.reset(np.arange(N), get_motion(name), rng)
    p0 = m.p_world_obj.copy()
    traj_p, traj_q = [m.p_world_obj.copy()], [m.q_world_obj.copy()]
    for _ in range(int(seconds / DT)):
        m.step(DT, rng)
        traj_p.append(m.p_world_obj.copy())
        traj_q.append(m.q_world_obj.copy())
    return m, p0, np.array(traj_p), np.array(traj_q)


def _speeds(traj_p):
    return np.linalg.norm(np.diff(traj_p, axis=0), axis=2) / DT


@pytest.mark.parametrize("name,vmax", [("linear", 0.05), ("linear_fast", 0.15), ("random", 0.05)])
def test_speed_statistics(name, vmax):
    _, _, P, _ = _run(name, 2.0)
    v = _speeds(P)
    assert v.max() <= vmax + 1e-9
    # speed is uniform in [0, vmax] per episode: mean ≈ vmax / 2, spread covers the range
    per_env = v[0]
    assert np.mean(per_env) == pytest.approx(vmax / 2, rel=0.08)
    assert np.quantile(per_env, 0.95) > 0.9 * vmax


def test_linear_has_no_rotation_and_constant_velocity_between_walls():
    m, _, P, Q = _run("linear", 1.0)
    assert np.allclose(Q, Q[0])
    d = np.diff(P, axis=0)
    # constant velocity between wall bounces: all but the few envs that hit a wall early
    same = np.all(np.abs(d[0] - d[1]) < 1e-9, axis=1)
    assert same.mean() > 0.95


def test_random_rotations_within_14_5_degrees_per_axis_per_segment():
    cfg = get_motion("random")
    _, _, _, Q = _run("random", cfg.rotation_period - 1e-6)
    steps = int((cfg.rotation_period - 1e-6) / DT)
    rel = quat_mul(Q[steps], quat_conj(Q[0]))
    rv = quat_to_rotvec(rel)
    assert np.degrees(np.abs(rv)).max() <= 14.5 + 0.5
    assert np.degrees(np.linalg.norm(rv, axis=1)).mean() > 5.0  # rotations actually happen


def test_disruptive_spikes_exceed_30_cm_s():
    _, _, P, _ = _run("disruptive", 12.0)
    v = _speeds(P)
    frac_spiking_envs = np.mean(v.max(axis=0) > 0.30 - 1e-9)
    assert frac_spiking_envs > 0.95
    assert np.median(v) <= 0.05 + 1e-9  # regular motion between spikes


@pytest.mark.parametrize("name", ["linear_se2", "random_se2", "linear_fast_se2"])
def test_se2_patterns_stay_on_the_table_plane_and_rotate_about_z_only(name):
    _, _, P, Q = _run(name, 3.0)
    assert np.allclose(P[..., 2], 0.05)
    rv = quat_to_rotvec(quat_mul(Q[-1], quat_conj(Q[0])))
    assert np.abs(rv[:, :2]).max() < 1e-9


@pytest.mark.parametrize("workspace", ["W_EARL", "W_KARL", "W_A"])
def test_objects_stay_inside_the_workspace_and_start_on_its_boundary(workspace):
    m, p0, P, _ = _run("linear_fast", 20.0, workspace)
    lo, hi = m.lower, m.upper
    assert np.all(P >= lo - 1e-9) and np.all(P <= hi + 1e-9)
    on_face = np.isclose(p0, lo).any(axis=1) | np.isclose(p0, hi).any(axis=1)
    assert on_face.all()


def test_workspace_sizes_match_the_paper():
    assert np.allclose(get_workspace("W_EARL").size, [0.4, 0.4, 0.4])
    assert np.allclose(get_workspace("W_KARL").size, [0.4, 0.7, 0.4])


def test_unknown_names_list_the_allowed_ones():
    with pytest.raises(UnknownNameError, match="allowed: .*linear"):
        get_motion("linaer")
    with pytest.raises(UnknownNameError, match="W_EARL"):
        get_workspace("W_C")


def test_paused_envs_keep_pose_velocity_and_timers():
    ws = get_workspace("W_EARL")
    m = ObjectMotion(200, ws, rest_height=0.05)
    rng = np.random.default_rng(3)
    m.reset_mixed(np.arange(200), [get_motion("random"), get_motion("disruptive")], np.arange(200) % 2, rng)
    paused = np.arange(200) < 100
    for _ in range(5):
        m.step(DT, rng)
    state = [a[paused].copy() for a in (m.p_world_obj, m.q_world_obj, m.v_world, m.v_base, m.w_world, m.t,
                                        m.next_dir, m.next_rot, m.spike_on)]
    moving_before = m.p_world_obj[~paused].copy()
    for _ in range(40):  # 4 s: direction changes, rotation segments and spikes fall due for the others
        m.step(DT, rng, paused=paused)
    after = [a[paused] for a in (m.p_world_obj, m.q_world_obj, m.v_world, m.v_base, m.w_world, m.t,
                                 m.next_dir, m.next_rot, m.spike_on)]
    assert all(np.array_equal(a, b) for a, b in zip(state, after))
    assert np.abs(m.p_world_obj[~paused] - moving_before).max() > 0.01
