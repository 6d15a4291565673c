"""The in-episode grasp judged in MuJoCo physics (karl/sim/grasp_physics.py, karl/sim/physics.py).

Real MuJoCo, full UR5e + 2F-85 physics model.  Objects float at workspace height (the env's
objects move in the air and are carried until a finger touches them); the arm is put on a grasp
by continuation IK from home, so it stays on the home branch.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from karl.errors import ConfigError
from karl.geometry import invert, make_T, mat_to_quat, quat_conj, quat_mul, quat_to_rotvec, rotvec_to_quat
from karl.grasping import load_grasp_pool
from karl.objects import find_object, load_object
from karl.objects.spec import primitive_object
from karl.sim.config import GraspJudgeConfig, load_robot_config
from karl.sim.grasp_physics import (
    HOLD_REASONS,
    GraspPhysics,
    dls_joint_velocity,
    judge_hold,
    lift_duration,
    lift_profile,
)
from karl.sim.kinematics import dh_fk, solve_ik
from karl.sim.physics import PhysicsGraspCheck
from karl.sim.robot import gripper_geometry

CFG = load_robot_config()
HOME = np.array(CFG.arm.home)
T_TOOL0_TCP = make_T(gripper_geometry().tcp, np.eye(3))
P_AIR = np.array([0.55, 0.0, 0.25])  # m, world: floating, 25 cm above the table


def Rz(a: float) -> np.ndarray:
    return make_T(np.zeros(3), rotvec_to_quat(np.array([0.0, 0.0, a])))


def Tx(x: float) -> np.ndarray:
    return make_T(np.array([x, 0.0, 0.0]), np.eye(3))


def arm_at(T_world_tcp: np.ndarray, q0: np.ndarray | None = None, steps: int = 20) -> np.ndarray:
    """Joint angles putting the TCP at ``T_world_tcp`` (base = world origin), walked from ``q0``/home."""
    q = HOME.copy() if q0 is None else np.asarray(q0, float).copy()
    T_goal = T_world_tcp @ invert(T_TOOL0_TCP)
    T0 = dh_fk(q[None])[0]
    r0, r1 = mat_to_quat(T0[:3, :3]), mat_to_quat(T_goal[:3, :3])
    rv = quat_to_rotvec(quat_mul(r1, quat_conj(r0)))
    n = steps if q0 is None else 1
    for k in range(1, n + 1):
        f = k / n
        T = make_T(T0[:3, 3] + f * (T_goal[:3, 3] - T0[:3, 3]), quat_mul(rotvec_to_quat(f * rv), r0))
        q, err = solve_ik(T, q, iters=100)
    assert err < 1e-6
    assert np.all(q > np.array(CFG.arm.lower)) and np.all(q < np.array(CFG.arm.upper))
    return q


def first_grasp(name: str) -> tuple[object, np.ndarray, np.ndarray]:
    """Object, its pool's first grasp ``T_obj_grasp`` and a floating pose ``T_world_obj`` that
    turns a side grasp's approach to world +x (away from the robot)."""
    if name == "cylinder":
        obj = primitive_object("cylinder")
        T_og = obj.T_obj_grasp[0]  # hand-written top-down grasp
    else:
        obj = load_object(name)
        T_og = load_grasp_pool(find_object(name).grasps_file).T_obj_grasp[0]
    a = T_og[:3, 2]
    yaw = -np.arctan2(a[1], a[0]) if abs(a[2]) < 0.9 else 0.0
    return obj, T_og, make_T(P_AIR, np.eye(3)) @ Rz(yaw)


@pytest.fixture(scope="module")
def checks():
    cache: dict[str, tuple] = {}

    def get(name: str):
        if name not in cache:
            obj, T_og, T_wo = first_grasp(name)
            cache[name] = (PhysicsGraspCheck(obj), T_og, T_wo)
        return cache[name]

    return get


def without_start_penetration_test():
    """The robot config with the ``fingers_inside_object`` test switched off."""
    gj = dataclasses.replace(CFG.grasp_judge, max_start_penetration=1.0)
    return dataclasses.replace(CFG, grasp_judge=gj)


def run_check(pc: PhysicsGraspCheck, T_og: np.ndarray, T_wo: np.ndarray, dT: np.ndarray = np.eye(4)):
    q = arm_at(T_wo @ T_og @ dT)
    return pc.check(q, T_wo[:3, 3], mat_to_quat(T_wo[:3, :3]))


# ----------------------------------------------------------------------------- gripper model


def test_fingers_open_to_the_stroke_and_close_in_the_2f85_closing_time():
    gp = GraspPhysics(primitive_object("cylinder"))
    g = CFG.gripper
    assert gp.closing_time == pytest.approx(g.stroke / g.speed)  # 0.567 s
    # object parked far from the hand: the fingers close on air
    s = gp.begin(HOME, np.zeros(6), [0.3, 0.6, 0.3], [1, 0, 0, 0], np.zeros(3), np.zeros(3))
    st = s.state()
    assert st.opening == pytest.approx(g.stroke, abs=1e-6)  # not the chord model's 85.9 mm
    assert st.pads_in_contact == 0 and not st.released
    h = 0.05
    t, opening = [], []
    for _ in range(int(round(0.8 / h))):
        st = s.advance(HOME, h, True)
        t.append(st.t)
        opening.append(st.opening)
    t, opening = np.array(t), np.array(opening)
    # the opening shrinks at the 2F-85's speed: half the stroke gone after half the closing time
    mid = np.interp(gp.closing_time / 2, t, opening)
    assert mid == pytest.approx(g.stroke / 2, abs=0.006)
    assert np.interp(gp.closing_time - 0.1, t, opening) > 0.01
    assert opening[-1] < g.hold_min_opening  # closed (≈ 1.5 mm)
    # and it opens again
    for _ in range(int(round(0.8 / h))):
        st = s.advance(HOME, h, False)
    assert st.opening == pytest.approx(g.stroke, abs=1e-4)


def test_arm_follows_the_commanded_joint_motion():
    """The physics arm moves as commanded (servo ramp + feed-forward), it is never frozen."""
    gp = GraspPhysics(primitive_object("cylinder"))
    qd = np.array([0.4, -0.3, 0.3, 0.2, -0.4, 0.5])  # rad/s
    s = gp.begin(HOME, qd, [0.3, 0.6, 0.3], [1, 0, 0, 0], np.zeros(3), np.zeros(3))
    q_cmd = HOME.copy()
    for _ in range(10):  # 1 s at 10 Hz
        q_cmd = q_cmd + 0.1 * qd
        st = s.advance(q_cmd, 0.1, False)
        assert np.abs(st.q - q_cmd).max() < 0.01  # rad
        T_cmd = dh_fk(q_cmd[None])[0] @ T_TOOL0_TCP
        assert np.linalg.norm(st.T_world_tcp[:3, 3] - T_cmd[:3, 3]) < 0.005  # m
    assert np.abs(st.q - HOME).max() > 0.4


def test_object_is_carried_until_a_finger_touches_it():
    obj, T_og, T_wo = first_grasp("cylinder")
    gp = GraspPhysics(obj)
    q = arm_at(T_wo @ T_og)
    v = np.array([0.0, 0.02, 0.0])
    s = gp.begin(q, np.zeros(6), T_wo[:3, 3], mat_to_quat(T_wo[:3, :3]), v, np.zeros(3))
    st = s.advance(q, 0.02, False, T_wo[:3, 3] + 0.02 * v, mat_to_quat(T_wo[:3, :3]), v, np.zeros(3))
    # open fingers do not touch: the floating object follows its script exactly, no gravity sag
    assert not st.released and np.allclose(st.T_world_obj[:3, 3], T_wo[:3, 3] + 0.02 * v, atol=1e-9)
    p = T_wo[:3, 3] + 0.02 * v
    for _ in range(10):
        p = p + 0.05 * v
        st = s.advance(q, 0.05, True, p, mat_to_quat(T_wo[:3, :3]), v, np.zeros(3))
        if st.released:
            break
    assert st.released and st.pads_in_contact >= 1


# ----------------------------------------------------------------------------- judged grasps


@pytest.mark.parametrize("name", ["cylinder", "soda can"])
def test_good_grasp_is_held(checks, name):
    pc, T_og, T_wo = checks(name)
    r = run_check(pc, T_og, T_wo)
    assert r.held and r.reason == "held", r
    assert r.contact_both and r.lift > 0.09
    assert 0.055 < r.opening < 0.07  # the object's width (6 cm cylinder, 6.6 cm can)
    st = pc.last_state
    assert st.pads_in_contact == 2 and st.finite and not st.warning and st.start_penetration == 0.0
    lift_t = lift_duration(pc.lift_height, pc.lift_speed, 0.7)
    # ≈ 2.5 s simulated
    assert st.t == pytest.approx(pc.close_time + pc.settle_time + lift_t + pc.hold_time, abs=0.05)


@pytest.mark.parametrize("name", ["cylinder", "soda can"])
@pytest.mark.parametrize("offset", [0.05, -0.05])
def test_grasp_offset_5cm_along_the_closing_axis_is_rejected(checks, name, offset):
    pc, T_og, T_wo = checks(name)
    r = run_check(pc, T_og, T_wo, Tx(offset))
    assert not r.held and r.reason == "fingers_inside_object"  # one pad starts 2.7–3.3 cm deep
    assert r.lift < 0.01 and not r.contact_both  # the other pad never reaches it: nothing lifted
    # rejected without the start-penetration test too (one pad at most, nothing lifted)
    loose = without_start_penetration_test()
    assert judge_hold(pc.last_state, float(T_wo[2, 3]), loose).reason in ("no_contact", "one_pad")


def test_off_centre_floating_object_is_held_until_both_pads_touch(checks):
    """1 cm off-centre along the closing axis: one pad pushes the object across for ~0.13 s
    before the other arrives; released at that first touch a floating object falls out of the hand."""
    pc, T_og, T_wo = checks("cylinder")
    r = run_check(pc, T_og, T_wo, Tx(0.01))
    assert r.held and pc.last_state.start_penetration == 0.0
    first = PhysicsGraspCheck(pc.physics.obj)
    first.physics = GraspPhysics(pc.physics.obj, release="first_touch")
    r = run_check(first, T_og, T_wo, Tx(0.01))
    assert not r.held and r.lift < -0.1


@pytest.mark.parametrize("name", ["soda can", "cereal box"])
def test_grasp_turned_90deg_about_the_approach_is_rejected(checks, name):
    """Pads on the can's 12 cm length / the box's 28 cm height: wider than the 85 mm stroke."""
    pc, T_og, T_wo = checks(name)
    assert run_check(pc, T_og, T_wo).held  # the nominal grasp of this pool holds
    r = run_check(pc, T_og, T_wo, Rz(np.pi / 2))
    assert not r.held
    assert r.reason == "fingers_inside_object"
    # The fingers start centimetres inside the object; MuJoCo's penetration recovery then wedges
    # it between the pads, and the other tests alone still reject it (but the can was lifted 9 cm
    # with both pads on it at a 12 cm opening: the "118 mm held" case of the old check).
    loose = without_start_penetration_test()
    v = judge_hold(pc.last_state, float(T_wo[2, 3]), loose)
    assert not v.held
    if name == "soda can":
        assert v.reason == "opening_beyond_stroke" and pc.last_state.opening > 0.1


def test_opening_beyond_the_stroke_and_every_other_reason(checks):
    pc, T_og, T_wo = checks("cylinder")
    assert run_check(pc, T_og, T_wo).held
    good, z0 = pc.last_state, float(T_wo[2, 3])
    assert judge_hold(good, z0) == judge_hold(good, z0, CFG)
    cases = {
        "opening_beyond_stroke": dict(opening=0.118),
        "opening_closed": dict(opening=0.004),
        "one_pad": dict(pads_in_contact=1),
        "no_contact": dict(pads_in_contact=0),
        "not_lifted": dict(object_height=z0 + 0.069),
        "non_finite": dict(finite=False),
        "mujoco_warning": dict(warning=True),
        "fingers_inside_object": dict(start_penetration=0.02),
    }
    assert set(cases) | {"held"} == set(HOLD_REASONS)
    for reason, change in cases.items():
        v = judge_hold(dataclasses.replace(good, **change), z0)
        assert not v.held and v.reason == reason
    assert judge_hold(dataclasses.replace(good, opening=CFG.gripper.stroke), z0).held  # bounds inclusive
    assert judge_hold(dataclasses.replace(good, object_height=z0 + 0.0701), z0).held


@pytest.mark.parametrize("inject", ["nan", "huge"])
def test_blown_up_state_is_rejected(checks, inject, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo appends its warnings to ./MUJOCO_LOG.TXT
    pc, T_og, T_wo = checks("cylinder")
    q = arm_at(T_wo @ T_og)
    s = pc.physics.begin(q, np.zeros(6), T_wo[:3, 3], mat_to_quat(T_wo[:3, :3]), np.zeros(3), np.zeros(3))
    for _ in range(8):
        st = s.advance(q, 0.1, True)
    assert st.pads_in_contact == 2 and st.finite and not st.warning
    od = pc.info.object_dof_adr
    if inject == "nan":
        s.data.qvel[od] = np.nan
        v = judge_hold(s.state(), float(T_wo[2, 3]))
        assert v.reason == "non_finite"
    else:
        s.data.qvel[od : od + 3] = 1e12  # m/s
    st = s.advance(q, 0.1, True)
    assert st.warning  # MuJoCo counted bad qvel/qacc (auto-reset is off, so the state stays bad)
    v = judge_hold(st, float(T_wo[2, 3]))
    assert not v.held and v.reason in ("non_finite", "mujoco_warning")


def test_moving_object_grasped_while_the_arm_follows_it():
    """5 cm/s object; 10 Hz control: close while following, scripted lift ≤ 0.25 m/s, hold 1 s."""
    obj, T_og, _ = first_grasp("cylinder")
    gp = GraspPhysics(obj)
    v = np.array([0.0, 0.05, 0.0])  # m/s
    quat = np.array([1.0, 0.0, 0.0, 0.0])
    p0 = P_AIR + np.array([0.0, -0.04, 0.0])
    h = 0.1  # s, control period
    q = arm_at(make_T(p0, np.eye(3)) @ T_og)
    qd = dls_joint_velocity(q, np.concatenate([v, np.zeros(3)]))
    s = gp.begin(q, qd, p0, quat, v, np.zeros(3))
    t = 0.0
    for _ in range(int(np.ceil(gp.closing_time / h))):  # CLOSING: the policy keeps tracking
        t += h
        p = p0 + v * t
        q = arm_at(make_T(p, np.eye(3)) @ T_og, q0=q)
        st = s.advance(q, h, True, p, quat, v, np.zeros(3))
    assert st.released and st.pads_in_contact == 2
    lift = CFG.grasp_judge.lift_height
    T0 = dh_fk(q[None])[0] @ T_TOOL0_TCP
    n_lift = int(np.ceil(lift_duration(lift, 0.25, 0.7) / h))
    z_prev = 0.0
    for k in range(n_lift):  # LIFT: scripted, TCP ≤ 0.25 m/s
        z = float(lift_profile((k + 1) * h, lift, 0.25, 0.7))
        assert (z - z_prev) / h <= 0.25 + 1e-9
        z_prev = z
        T = T0.copy()
        T[2, 3] += z
        q = arm_at(T, q0=q)
        s.advance(q, h, True)
    for _ in range(int(round(CFG.grasp_judge.hold_time / h))):  # HOLD
        st = s.advance(q, h, True)
    v_ = judge_hold(st, float(p0[2]))
    assert v_.held, v_
    # the object sits in the hand where the grasp put it (it did not slip or swing)
    T_tcp_obj = invert(st.T_world_tcp) @ st.T_world_obj
    assert np.linalg.norm(T_tcp_obj[:3, 3] - invert(T_og)[:3, 3]) < 0.01


def test_sessions_are_independent(checks):
    """Two live sessions stepped in turn give the same states as one alone."""
    pc, T_og, T_wo = checks("cylinder")
    q = arm_at(T_wo @ T_og)
    args = (np.zeros(6), T_wo[:3, 3], mat_to_quat(T_wo[:3, :3]), np.zeros(3), np.zeros(3))
    a, b = pc.physics.begin(q, *args), pc.physics.begin(HOME, *args)
    solo = pc.physics.begin(q, *args)
    for _ in range(6):
        sa = a.advance(q, 0.1, True)
        b.advance(HOME, 0.1, False)
        s1 = solo.advance(q, 0.1, True)
    np.testing.assert_array_equal(sa.T_world_obj, s1.T_world_obj)
    assert sa.opening == s1.opening


def test_session_control_step_cost(checks):
    """Per-control-step (0.1 s simulated) wall time of a session, and of one full judged grasp."""
    pc, T_og, T_wo = checks("cylinder")
    q = arm_at(T_wo @ T_og)
    run_check(pc, T_og, T_wo)  # warm caches
    t0 = time.perf_counter()
    r = run_check(pc, T_og, T_wo)
    full = time.perf_counter() - t0
    s = pc.physics.begin(q, np.zeros(6), T_wo[:3, 3], mat_to_quat(T_wo[:3, :3]), np.zeros(3), np.zeros(3))
    t0 = time.perf_counter()
    for _ in range(25):  # 2.5 s
        s.advance(q, 0.1, True)
    per_step = (time.perf_counter() - t0) / 25
    print(f"\nfull close+settle+lift+hold ({pc.last_state.t:.2f} s simulated): {full:.3f} s wall; "
          f"one 0.1 s control step: {1e3 * per_step:.1f} ms")
    assert r.held
    assert per_step < 0.05  # target ≈ 3–6 ms; generous for a loaded CI machine


# ----------------------------------------------------------------------------- config


def test_grasp_judge_config_is_validated():
    gj = CFG.grasp_judge
    assert (gj.lift_height, gj.min_rise, gj.hold_time) == (0.10, 0.07, 1.0)
    with pytest.raises(ConfigError):
        GraspJudgeConfig(lift_height=0.1, min_rise=0.2, hold_time=1.0, max_start_penetration=0.01).validate()
    with pytest.raises(ConfigError):
        GraspJudgeConfig(lift_height=0.1, min_rise=0.07, hold_time=-1.0,
                         max_start_penetration=0.01).validate()
    from karl.config import from_dict

    with pytest.raises(ConfigError, match="missing key"):
        from_dict(GraspJudgeConfig, {"lift_height": 0.1, "min_rise": 0.07, "hold_time": 1.0})


def test_finger_contact_summary_reads_pads_count_and_depth():
    """The one-pass contact reader behind the release rule, the pad count and the start penetration:
    only finger–object pairs count (either order), pads are told apart, depth = max(0, −dist), and a
    non-finite depth reads as inf (a blown-up start fails the judge)."""
    from karl.sim.grasp_physics import _finger_contact_summary

    is_finger = np.array([False, True, True, True, False, False])  # geoms 1, 2 pads; 3 a finger back
    is_obj = np.array([False, False, False, False, True, True])  # geoms 4, 5 the object
    pad_of = np.array([-1, 0, 1, -1, -1, -1])
    geom = np.array([[0, 4], [4, 1], [3, 5], [1, 2], [2, 5], [9, 9]], np.int32)  # last row beyond n
    dist = np.array([-0.05, -0.002, 0.001, -0.03, -0.004, np.nan])
    assert _finger_contact_summary(geom, dist, 5, is_finger, is_obj, pad_of) == (True, True, 3, 0.004)
    assert _finger_contact_summary(geom, dist, 3, is_finger, is_obj, pad_of) == (True, False, 2, 0.002)
    assert _finger_contact_summary(geom, dist, 1, is_finger, is_obj, pad_of) == (False, False, 0, 0.0)
    dist[2] = np.inf
    assert _finger_contact_summary(geom, dist, 3, is_finger, is_obj, pad_of) == (True, False, 2, np.inf)
