"""The safety layer in front of every robot backend: each rule on the sim backend, and its config."""

import time

import numpy as np
import pytest

from karl.errors import ConfigError, KarlError
from karl.robot import Camera, Robot
from karl.robot.safety import CollisionCheck, SafeRobot, load_safety_config, require_safe
from karl.robot.sim import SimRobot, SimWorld
from karl.sim.config import load_robot_config
from karl.sim.grasp_physics import dls_joint_velocity
from karl.sim.kinematics import dh_fk, solve_ik

PERIOD = 0.05
HOME = np.asarray(load_robot_config().arm.home)


@pytest.fixture(scope="module")
def world():
    return SimWorld(None, motion=None, object_start="away", visual=False)


@pytest.fixture(scope="module")
def collision():
    return CollisionCheck("simple", load_safety_config().collision.margin)


def _reset(world, q0=HOME):
    world.q, world.qd, world.qd_cmd, world.t = np.array(q0, float), np.zeros(6), np.zeros(6), 0.0


def _safe(world, collision, cfg=None, q0=HOME, **kw):
    _reset(world, q0)
    return SafeRobot(SimRobot(world), cfg, period_s=PERIOD, collision=collision, **kw)


def _drive(safe, qd_of_q, steps, pose_age=0.0):
    """Command ``qd_of_q(q)`` every period for ``steps`` steps; the verdicts."""
    out = []
    for _ in range(steps):
        s = safe.joint_state()
        out.append(safe.command_joint_velocity(qd_of_q(s.q), pose_age_s=pose_age))
        safe.sleep_until(s.t + PERIOD)
    return out


def _tcp_velocity(v_world):
    return lambda q: dls_joint_velocity(q, np.array([*v_world, 0.0, 0.0, 0.0]))


def test_backends_meet_the_protocols(world, collision):
    from karl.robot.sim import SimCamera

    safe = _safe(world, collision)
    assert isinstance(SimRobot(world), Robot) and isinstance(safe, Robot)
    cam_world = SimWorld(None, motion=None, object_start="away")
    cam = SimCamera(cam_world, width=64, height=48)
    try:
        assert isinstance(cam, Camera)
        f = cam.read()
        assert f.depth.shape == (48, 64) and f.T_world_cam is None and cam.T_flange_cam.shape == (4, 4)
    finally:
        cam.close()


def test_limits_scale_joint_speed_tcp_speed_and_acceleration(world, collision):
    safe = _safe(world, collision)
    prof = safe.profile
    qd_prev = np.zeros(6)
    for v in _drive(safe, lambda q: np.array([3.0, -3.0, 3.0, 3.0, 3.0, 3.0]), 30):
        assert v.rule is None and v.scaled and v.sent
        assert np.all(np.abs(v.qd) <= np.asarray(prof.joint_speed) + 1e-9)
        assert np.all(np.abs(v.qd - qd_prev) <= np.asarray(prof.joint_acceleration) * PERIOD + 1e-9)
        qd_prev = v.qd
    from karl.sim.limits import tcp_speed

    assert tcp_speed(world.q[None], qd_prev[None], safe.p_tool0_tcp)[0] <= prof.tcp_speed * 1.02
    np.testing.assert_array_equal(world.qd_cmd, qd_prev)  # what passed is what the arm follows


def test_workspace_box_stops_the_tcp_before_it_leaves(world, collision):
    from karl.sim.limits import tcp_position

    z_home = float(tcp_position(HOME[None], _tcp())[0, 2])
    cfg = load_safety_config()
    cfg = cfg.replace(workspace={"lower": list(cfg.workspace.lower), "upper": [0.9, 0.55, z_home + 0.03]})
    safe = _safe(world, collision, cfg)
    verdicts = _drive(safe, _tcp_velocity([0.0, 0.0, 0.2]), 40)
    rules = [v.rule for v in verdicts]
    assert "workspace" in rules and rules[0] is None
    assert safe.tcp_world(world.q)[2] <= z_home + 0.03  # never left the box
    back = _drive(safe, _tcp_velocity([0.0, 0.0, -0.1]), 3)  # moving back in is allowed
    assert all(v.rule is None for v in back)


def _tcp():
    from karl.sim.robot import gripper_geometry

    return gripper_geometry().tcp


def _flange_down_to(z_tcp):
    """Joint angles with the TCP at height ``z_tcp`` (m) below the home TCP, orientation as at home."""
    T = dh_fk(HOME[None])[0]
    T[2, 3] -= T[2, 3] - _tcp()[2] - z_tcp  # the tool points down: the TCP is tcp_z below the flange
    q, err = solve_ik(T, HOME)
    assert err < 1e-6
    return q


def test_table_collision_check_stops_the_arm_before_contact(world, collision):
    q0 = _flange_down_to(0.06)
    assert not collision(q0)
    safe = _safe(world, collision, q0=q0)
    rules = [v.rule for v in _drive(safe, _tcp_velocity([0.0, 0.0, -0.15]), 40)]
    assert "collision" in rules and rules[0] is None
    assert not collision(world.q) and safe.tcp_world(world.q)[2] > 0.005  # stopped short of the table
    assert world.qd_cmd.tolist() == [0.0] * 6


def test_self_collision_of_the_next_configuration(world, collision):
    folded = HOME + np.array([0.0, 0.0, 2.5, 1.0, 0.0, 0.0])  # elbow folded: the fingers reach the upper arm
    pairs = collision.pairs(folded)
    assert (
        pairs and all("table" not in a + b for a, b in pairs) and any("upper_arm" in a + b for a, b in pairs)
    )
    assert collision.pairs(HOME) == []
    cfg = load_safety_config()
    cfg = cfg.replace(workspace={"lower": [-1.0, -1.0, -1.0], "upper": [1.0, 1.0, 1.5]})  # only this rule
    safe = _safe(world, collision, cfg)
    direction = (folded - HOME) / np.max(np.abs(folded - HOME))
    rules = [v.rule for v in _drive(safe, lambda q: 0.8 * direction, 80)]
    assert "collision" in rules and rules[0] is None and not collision(world.q)


def test_joint_limit_margin(world, collision):
    q0 = HOME.copy()
    q0[5] = load_robot_config().arm.upper[5] - 0.08
    safe = _safe(world, collision, q0=q0)
    rules = [v.rule for v in _drive(safe, lambda q: np.array([0, 0, 0, 0, 0, 1.0]), 20)]
    assert "joint_limit" in rules and world.q[5] <= load_robot_config().arm.upper[5] - 0.05 + 1e-9


def test_stale_pose_stops_until_a_fresh_pose_arrives(world, collision):
    safe = _safe(world, collision)
    qd = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.05])
    assert safe.command_joint_velocity(qd, pose_age_s=0.1).rule is None
    max_age = safe.cfg.pose.max_age_s
    assert safe.command_joint_velocity(qd, pose_age_s=max_age + 0.01).rule == "stale_pose"
    assert world.qd_cmd.tolist() == [0.0] * 6
    assert safe.command_joint_velocity(qd, pose_age_s=None).rule == "stale_pose"  # no pose at all
    assert safe.command_joint_velocity(qd, pose_age_s=0.0).rule is None and safe.fault is None  # not latched


def test_watchdog_latches_when_a_step_misses_its_deadline(world, collision):
    safe = _safe(world, collision)
    qd = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.05])
    assert safe.command_joint_velocity(qd, pose_age_s=0.0).rule is None
    safe.sleep_until(safe.time() + safe.deadline_s + PERIOD)  # a slow step
    v = safe.command_joint_velocity(qd, pose_age_s=0.0)
    assert v.rule == "watchdog" and safe.fault == "watchdog" and world.qd_cmd.tolist() == [0.0] * 6
    assert safe.command_joint_velocity(qd, pose_age_s=0.0).rule == "fault"  # latched
    safe.reset_fault()
    assert safe.command_joint_velocity(qd, pose_age_s=0.0).rule is None
    # a stopped arm needs no watchdog: a slow step after a stop (a long cold registration) is no fault
    assert safe.command_joint_velocity(qd, pose_age_s=None).rule == "stale_pose"
    safe.sleep_until(safe.time() + 10 * safe.deadline_s)
    assert safe.command_joint_velocity(qd, pose_age_s=0.0).rule is None and safe.fault is None


def test_background_watchdog_stops_a_hung_loop(collision):
    w = SimWorld(None, motion=None, object_start="away", visual=False, realtime=True)
    safe = SafeRobot(SimRobot(w), period_s=PERIOD, collision=collision)
    try:
        assert safe._thread is not None
        assert safe.command_joint_velocity(np.array([0, 0, 0, 0, 0, 0.05]), pose_age_s=0.0).rule is None
        assert w.qd_cmd[5] > 0
        time.sleep(safe.deadline_s + 0.15)  # the loop "hangs": no command
        assert safe.fault == "watchdog" and w.qd_cmd.tolist() == [0.0] * 6
    finally:
        safe.close()


def test_invalid_command_latches_and_dry_run_sends_nothing(world, collision):
    safe = _safe(world, collision)
    assert safe.command_joint_velocity(np.full(6, np.nan), pose_age_s=0.0).rule == "invalid_command"
    assert safe.fault == "invalid_command"
    dry = _safe(world, collision, dry_run=True)
    q0 = world.q.copy()
    vs = _drive(dry, lambda q: np.array([0.5, 0, 0, 0, 0, 0]), 5)
    assert all(v.rule is None and not v.sent for v in vs) and abs(vs[-1].qd[0]) > 0
    np.testing.assert_array_equal(world.q, q0)  # the arm never moved


def test_nothing_bypasses_the_layer(world, collision):
    from karl.robot.session import run_session

    raw = SimRobot(world)
    with pytest.raises(KarlError, match="safety layer"):
        require_safe(raw)
    with pytest.raises(KarlError, match="safety layer"):
        run_session(raw, None, None, max_time_s=1.0)
    with pytest.raises(KarlError, match="already"):
        SafeRobot(_safe(world, collision), period_s=PERIOD)


def test_safety_config_is_validated_at_load(tmp_path):
    from karl.config import builtin_path

    text = builtin_path("safety").read_text()
    cfg = load_safety_config()
    assert cfg.version == 1 and cfg.limit_profile == "cell_safe" and cfg.pose.max_age_s > 0
    for bad, needle in [
        (text.replace("version = 1", "version = 2"), "version"),
        (text.replace('limit_profile = "cell_safe"', 'limit_profile = "fast"'), "limit profile"),
        (text.replace("max_age_s = 1.0", "max_age_s = -1.0"), "max_age_s"),
        (text.replace("[stop]", "[stop]\nspeed = 3"), "unknown key"),
        (text.replace("upper = [0.90, 0.55, 0.85]", "upper = [0.10, 0.55, 0.85]"), "workspace.lower"),
        (text.replace('scene = "simple"', 'scene = "kitchen"'), "collision.scene"),
    ]:
        p = tmp_path / "safety.toml"
        p.write_text(bad)
        with pytest.raises(ConfigError, match=needle):
            load_safety_config(p)
        load_safety_config.cache_clear()
