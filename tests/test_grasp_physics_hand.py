"""The physics judge's hand world (``GraspPhysics(world="hand")``): the gripper alone on the commanded
flange pose, judged as the full-arm world judges it.

Real MuJoCo.  The scenes and scripted grasps are those of ``tests/test_grasp_physics.py`` (objects
floating 25 cm above the table, the arm put on a grasp by continuation IK from home); the verdict tests run
in both worlds.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_grasp_physics import (CFG, HOME, T_TOOL0_TCP, Rz, Tx, arm_at, first_grasp,
                                without_start_penetration_test)

from karl.errors import UnknownNameError
from karl.geometry import mat_to_quat
from karl.objects.spec import GeomPart, primitive_object
from karl.sim.grasp_physics import WORLDS, GraspPhysics, judge_hold
from karl.sim.kinematics import dh_fk
from karl.sim.physics import PhysicsGraspCheck
from karl.sim.scene import build_scene
from karl.task.config import load_env_config
from karl.task.grasp_event import PhysicsJudge


def wide_box():
    """A 10 × 6 × 10 cm box (wider than the 85 mm stroke along x) and its top grasp closing along x."""
    box = primitive_object("box")
    wide = dataclasses.replace(box, name="wide box", parts=(GeomPart("box", (0.05, 0.03, 0.05)),),
                               extent=(0.05, 0.03, 0.05))
    k = int(np.argmax([abs(T[0, 0]) if abs(T[2, 2]) > 0.9 else 0.0 for T in box.T_obj_grasp]))
    return wide, box.T_obj_grasp[k]


@pytest.fixture(scope="module")
def checks():
    """``get(name, world)`` -> (PhysicsGraspCheck, T_obj_grasp, T_world_obj), built once each."""
    cache: dict[tuple[str, str], tuple] = {}

    def get(name: str, world: str):
        if (name, world) not in cache:
            if name == "wide box":
                obj, T_og = wide_box()
                T_wo = first_grasp("cylinder")[2]
            else:
                obj, T_og, T_wo = first_grasp(name)
            cache[(name, world)] = (PhysicsGraspCheck(obj, world=world), T_og, T_wo)
        return cache[(name, world)]

    return get


def run(checks, name: str, world: str, dT: np.ndarray = np.eye(4), v: np.ndarray | None = None):
    pc, T_og, T_wo = checks(name, world)
    q = arm_at(T_wo @ T_og @ dT)
    return pc.check(q, T_wo[:3, 3], mat_to_quat(T_wo[:3, :3]), v), pc, T_wo


# ----------------------------------------------------------------------------- the world itself


def test_hand_world_has_no_arm_and_the_same_gripper_and_object():
    obj = primitive_object("cylinder")
    arm, hand = GraspPhysics(obj, world="arm"), GraspPhysics(obj, world="hand")
    assert hand.info.arm_qpos_adr.size == 0 and hand.model.nu == 2  # the two finger servos only
    assert arm.model.nu == 8 and hand.model.nbody < arm.model.nbody
    a, b = arm.model, hand.model
    for name in ("pad_0", "pad_1", "finger_back_0", "finger_back_1", "object_0", "table"):
        ga, gb = a.geom(name), b.geom(name)
        for attr in ("size", "friction", "solref", "solimp", "condim", "contype", "conaffinity", "priority"):
            np.testing.assert_array_equal(getattr(ga, attr), getattr(gb, attr), err_msg=f"{name}.{attr}")
    for k in range(2):  # the finger servos
        for attr in ("actuator_gainprm", "actuator_biasprm", "actuator_forcerange", "actuator_ctrlrange"):
            np.testing.assert_array_equal(getattr(a, attr)[k], getattr(b, attr)[k], err_msg=attr)
    np.testing.assert_array_equal(a.body("object").mass, b.body("object").mass)
    for attr in ("slide_open", "slide_closed", "slide_rate"):
        assert getattr(hand, attr) == getattr(arm, attr), attr
    with pytest.raises(UnknownNameError, match="world"):
        GraspPhysics(obj, world="wrist")
    model, info = build_scene(obj, mode="physics", mount="hand")
    assert info.robot_geoms.size and set(info.pad_geoms) <= set(info.robot_geoms)
    assert GraspPhysics(obj, "complex", world="hand").info.obstacle_geoms.size == 5  # shelf and wall stay


def test_hand_follows_the_commanded_joints_exactly():
    """The hand is on the flange pose of the commanded joints (no servo lag), ``state().q`` is the command."""
    gp = GraspPhysics(primitive_object("cylinder"), world="hand")
    qd = np.array([0.4, -0.3, 0.3, 0.2, -0.4, 0.5])  # rad/s
    s = gp.begin(HOME, qd, [0.3, 0.6, 0.3], [1, 0, 0, 0], np.zeros(3), np.zeros(3))
    q_cmd = HOME.copy()
    for _ in range(5):  # 0.5 s at 10 Hz
        q_cmd = q_cmd + 0.1 * qd
        st = s.advance(q_cmd, 0.1, False)
        np.testing.assert_array_equal(st.q, q_cmd)
        # the TCP site is read at the start of the period's last substep: one substep (2 ms) short of q_cmd
        T_cmd = dh_fk((q_cmd - 0.002 * qd)[None])[0] @ T_TOOL0_TCP
        np.testing.assert_allclose(st.T_world_tcp, T_cmd, atol=1e-9)  # m (base at the world origin)
    # a robot base elsewhere moves the hand with it
    moved = dataclasses.replace(CFG, arm=dataclasses.replace(CFG.arm, base_pos=(0.1, -0.2, 0.05)))
    st = GraspPhysics(primitive_object("cylinder"), world="hand", robot_cfg=moved).begin(
        HOME, np.zeros(6), [0.3, 0.6, 0.3], [1, 0, 0, 0], np.zeros(3), np.zeros(3)).state()
    T_home = dh_fk(HOME[None])[0] @ T_TOOL0_TCP
    np.testing.assert_allclose(st.T_world_tcp[:3, 3], T_home[:3, 3] + [0.1, -0.2, 0.05], atol=1e-9)


def test_judge_world_is_configured_and_threaded_to_the_physics_judge():
    cfg = load_env_config()
    assert cfg.judge_world == "arm"  # the default until the hand world is adopted
    assert cfg.replace(judge_world="hand").judge_world == "hand"
    with pytest.raises(UnknownNameError, match="physics judge world 'wrist'.*allowed: arm, hand"):
        cfg.replace(judge_world="wrist")
    assert PhysicsJudge(primitive_object("cylinder"), "simple", world="hand").world.world == "hand"


# ----------------------------------------------------------------------------- verdicts, both worlds


@pytest.mark.parametrize("world", WORLDS)
def test_good_grasp_is_held(checks, world):
    r, pc, _ = run(checks, "cylinder", world)
    assert r.held and r.reason == "held", r
    assert r.lift > 0.09 and 0.055 < r.opening < 0.065
    assert pc.last_state.pads_in_contact == 2 and pc.last_state.start_penetration == 0.0


@pytest.mark.parametrize("world", WORLDS)
def test_offset_5cm_is_rejected(checks, world):
    r, pc, T_wo = run(checks, "cylinder", world, Tx(0.05))
    assert not r.held and r.reason == "fingers_inside_object"
    assert judge_hold(pc.last_state, float(T_wo[2, 3]), without_start_penetration_test()).reason in (
        "no_contact", "one_pad")


@pytest.mark.parametrize("world", WORLDS)
def test_turned_90deg_about_the_approach_is_rejected(checks, world):
    r, pc, T_wo = run(checks, "soda can", world, Rz(np.pi / 2))
    assert not r.held and r.reason == "fingers_inside_object"
    v = judge_hold(pc.last_state, float(T_wo[2, 3]), without_start_penetration_test())
    assert not v.held and v.reason == "opening_beyond_stroke" and pc.last_state.opening > 0.1


@pytest.mark.parametrize("world", WORLDS)
def test_object_wider_than_the_stroke_is_rejected(checks, world):
    """Pads across a 10 cm box: the open fingers (85 mm) start 7.5 mm inside it, within the start-penetration
    allowance; the pads are pushed apart past the stroke and the object is lifted, but the opening fails."""
    r, pc, _ = run(checks, "wide box", world)
    assert not r.held and r.reason == "opening_beyond_stroke"
    assert 0.005 < pc.last_state.start_penetration < 0.01
    assert r.opening > CFG.gripper.stroke + 0.01 and r.contact_both


@pytest.mark.parametrize("world", WORLDS)
def test_blown_up_state_is_rejected(checks, world, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo appends its warnings to ./MUJOCO_LOG.TXT
    pc, T_og, T_wo = checks("cylinder", world)
    q = arm_at(T_wo @ T_og)
    s = pc.physics.begin(q, np.zeros(6), T_wo[:3, 3], mat_to_quat(T_wo[:3, :3]), np.zeros(3), np.zeros(3))
    for _ in range(8):
        st = s.advance(q, 0.1, True)
    assert st.pads_in_contact == 2 and st.finite and not st.warning
    s.data.qvel[pc.info.object_dof_adr] = np.nan
    assert judge_hold(s.state(), float(T_wo[2, 3])).reason == "non_finite"
    st = s.advance(q, 0.1, True)
    v = judge_hold(st, float(T_wo[2, 3]))
    assert not v.held and v.reason in ("non_finite", "mujoco_warning")


# ----------------------------------------------------------------------------- agreement


#: Closures judged in both worlds (the nominal cylinder grasp is :func:`test_good_grasp_is_held`'s).
SCRIPTED = {
    "cylinder 1 cm off": ("cylinder", Tx(0.01), None),
    "cylinder 2.5 cm off": ("cylinder", Tx(0.025), None),
    "cylinder moving 4 cm/s": ("cylinder", np.eye(4), np.array([0.0, 0.04, 0.0])),
    "soda can": ("soda can", np.eye(4), None),
    "cereal box": ("cereal box", np.eye(4), None),
}


def test_hand_and_arm_give_the_same_verdicts_on_scripted_closures(checks):
    out = {}
    for label, (name, dT, v) in SCRIPTED.items():
        (ra, *_), (rh, *_) = run(checks, name, "arm", dT, v), run(checks, name, "hand", dT, v)
        out[label] = (ra.reason, rh.reason, round(ra.lift, 3), round(rh.lift, 3))
        assert ra.held == rh.held and ra.reason == rh.reason, out
        assert abs(ra.lift - rh.lift) < 0.01 and abs(ra.opening - rh.opening) < 0.002, out
    assert {a for a, *_ in out.values()} > {"held"}  # both accepted and rejected closures among them


def test_world_comparison_matches_closures_by_object_episode_and_order():
    """``karl.bench.judge_world``'s bookkeeping on hand-made closure logs (no MuJoCo)."""
    from karl.bench.judge_world import keyed_closures, verdict_agreement

    arm = keyed_closures([("can", 0, True, False, "closure:no_contact"), ("can", 0, True, True, "held"),
                          ("can", 1, False, True, "held"), ("box", 0, False, False, "not_lifted")])
    hand = keyed_closures([("can", 0, True, False, "closure:no_contact"), ("can", 0, True, False, "one_pad"),
                           ("can", 0, True, True, "held"), ("can", 1, False, True, "held")])
    assert arm[("can", 0, 1)] == (True, "held") and hand[("can", 0, 1)] == (False, "one_pad")
    r = verdict_agreement(arm, hand)
    assert (r["closures"], r["identical"], r["only_arm"], r["only_hand"]) == (3, 2, 1, 1)
    assert r["confusion"] == {"arm_pass_hand_pass": 1, "arm_pass_hand_fail": 1, "arm_fail_hand_pass": 0,
                              "arm_fail_hand_fail": 1}
    assert r["differing"] == {"held -> one_pad": 1} and r["differing_closures"] == [["can", 0, 1]]
    assert r["first_closures"]["closures"] == 2 and r["first_closures"]["identical_pct"] == 100.0
    lo, hi = r["identical_ci95_pct"]
    assert lo < 100 * 2 / 3 < hi


def _stalled_finger_force(stall: str) -> float:
    """Milk carton, TCP 20 mm off-centre along the closing axis, hand and object still: the largest finger
    servo force (N) while the object is still carried (one pad on it, the other not yet)."""
    obj, T_og, T_wo = first_grasp("milk carton")
    ph = GraspPhysics(obj, "simple", world="hand", stall=stall)
    q = arm_at(T_wo @ T_og @ Tx(0.02))
    p, quat, zero = T_wo[:3, 3], mat_to_quat(T_wo[:3, :3]), np.zeros(3)
    s = ph.begin(q, np.zeros(6), p, quat, zero, zero)
    acts = ph.info.gripper_actuators
    carried_force = 0.0
    for _ in range(12):
        st = s.advance(q, 0.05, True, p, quat, zero, zero)
        if not st.released:
            carried_force = max(carried_force, float(np.abs(s.data.actuator_force[acts]).max()))
    assert st.released and st.pads_in_contact == 2
    return carried_force


def test_finger_stall_hold_does_not_wind_the_servo_up_against_a_carried_object():
    push_force = _stalled_finger_force("push")
    hold_force = _stalled_finger_force("hold")
    assert push_force > 60.0  # the stalled finger presses towards the 100 N limit before the release
    assert hold_force < 25.0  # held: the grip builds only once both pads touch


def test_finger_stall_is_checked_and_taken_from_the_robot_config():
    from karl.errors import ConfigError
    from karl.sim.config import GraspJudgeConfig

    obj, _, _ = first_grasp("soda can")
    with pytest.raises(UnknownNameError):
        GraspPhysics(obj, "simple", world="hand", stall="wobble")
    with pytest.raises(ConfigError, match="finger_stall"):
        GraspJudgeConfig(lift_height=0.1, min_rise=0.07, hold_time=1.0, max_start_penetration=0.01,
                         finger_stall="wobble").validate()
    cfg = dataclasses.replace(CFG, grasp_judge=dataclasses.replace(CFG.grasp_judge, finger_stall="hold"))
    assert GraspPhysics(obj, "simple", world="hand", robot_cfg=cfg).stall == "hold"
    assert GraspPhysics(obj, "simple", world="hand").stall == CFG.grasp_judge.finger_stall
