"""Motion-limit profiles (robot.toml [limits.*]) and the batched joint-velocity limiter."""

from pathlib import Path

import numpy as np
import pytest

from karl.config import builtin_path
from karl.errors import ConfigError, UnknownNameError
from karl.sim.config import get_limit_profile, load_robot_config
from karl.sim.kinematics import dh_fk
from karl.sim.limits import JointLimiter, limit_joint_velocity, tcp_jacobian, tcp_position, tcp_speed

#: A TCP 17 cm out along the flange z axis (about where the 2F-85's fingertips are).
P_TOOL0_TCP = np.array([0.0, 0.0, 0.17])
HOME = np.asarray(load_robot_config().arm.home)


def _fk_tcp(q):
    T = dh_fk(q)
    return T[:, :3, :3] @ P_TOOL0_TCP + T[:, :3, 3]


# ----------------------------------------------------------------------------- profiles
def test_profiles_load_with_the_documented_numbers():
    cfg = load_robot_config()
    safe = cfg.limits()
    assert safe.name == "cell_safe" == cfg.arm.limit_profile
    assert safe.tcp_speed == 0.25
    assert safe.joint_speed == (1.05,) * 6 and safe.joint_acceleration == (1.4,) * 6
    rated = cfg.limits("ur5e_rated")
    assert rated.tcp_speed == 1.0 and rated.joint_speed == pytest.approx((np.pi,) * 6, abs=1e-4)
    assert all(a > 1.4 for a in rated.joint_acceleration)
    assert get_limit_profile() == safe and get_limit_profile("ur5e_rated") == rated


def test_unknown_profile_names_list_the_known_ones():
    with pytest.raises(UnknownNameError, match="allowed: cell_safe, ur5e_rated"):
        load_robot_config().limits("cell_saef")


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "robot.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    "old,new,match",
    [
        ('limit_profile = "cell_safe"', 'limit_profile = "fast"', "limit_profile 'fast'"),
        ("joint_speed = [1.05, 1.05, 1.05, 1.05, 1.05, 1.05]", "joint_speed = [1.05, 1.05]", "6 values"),
        ("tcp_speed = 0.25", "tcp_speed = -0.25", "positive"),
        ("joint_speed = [1.05, 1.05, 1.05, 1.05, 1.05, 1.05]", "joint_speed = [4.0, 1.05, 1.05, 1.05, 1.05, 1.05]",
         "exceeds arm.velocity_limit"),
        ("tcp_speed = 0.25", "tcp_speed = 0.25\nspeed = 1.0", "unknown key"),
    ],
)
def test_bad_profiles_fail_at_load(tmp_path, old, new, match):
    text = builtin_path("robot").read_text()
    assert old in text
    with pytest.raises(ConfigError, match=match):
        load_robot_config(_write(tmp_path, text.replace(old, new, 1)))


def test_a_robot_config_without_profiles_fails_at_load(tmp_path):
    text = builtin_path("robot").read_text()
    start = text.index("[limits.cell_safe]")
    stop = text.index("[gripper]")
    text = text[:start] + text[stop:]
    with pytest.raises(ConfigError, match=r"\[limits.NAME\]"):
        load_robot_config(_write(tmp_path, text))


# ----------------------------------------------------------------------------- kinematics
def test_tcp_position_and_jacobian_match_the_dh_chain():
    rng = np.random.default_rng(0)
    q = rng.uniform(-2 * np.pi, 2 * np.pi, (200, 6))
    assert np.allclose(tcp_position(q, P_TOOL0_TCP), _fk_tcp(q), atol=1e-14)
    eps = 1e-6
    J_fd = np.stack([(_fk_tcp(q + eps * e) - _fk_tcp(q - eps * e)) / (2 * eps) for e in np.eye(6)], axis=-1)
    assert np.abs(tcp_jacobian(q, P_TOOL0_TCP) - J_fd).max() < 1e-8
    qd = rng.normal(size=(200, 6))
    assert np.allclose(tcp_speed(q, qd, P_TOOL0_TCP), np.linalg.norm(J_fd @ qd[..., None], axis=(1, 2)), atol=1e-7)


# ----------------------------------------------------------------------------- limiter
def _jac_fd(q):
    eps = 1e-7
    return np.stack([(_fk_tcp(q + eps * e) - _fk_tcp(q - eps * e)) / (2 * eps) for e in np.eye(6)], axis=-1)


def _reference(q, qvel_prev, qd_cmd, dt, profile):
    """The docstring's steps in plain numpy, one arm at a time (J by finite differences of dh_fk)."""
    vj, aj, vt = np.asarray(profile.joint_speed), np.asarray(profile.joint_acceleration), profile.tcp_speed
    A = aj * dt
    K = max(1.0, np.max(vj / aj) / dt)
    Jm_all, Jn_all = _jac_fd(q + 0.5 * dt * qvel_prev), _jac_fd(q + 1.5 * dt * qvel_prev)
    out = np.empty_like(q)
    for i in range(len(q)):
        Jm, Jn, prev, cmd = Jm_all[i], Jn_all[i], qvel_prev[i], qd_cmd[i]
        q1 = min(1.0, np.min(vj / np.abs(cmd))) * cmd  # 1.
        vm, vn = Jm @ q1, Jn @ q1  # 2.
        v_max = max(np.linalg.norm(vm), np.linalg.norm(vn), np.linalg.norm(vm + K * (vn - vm)))
        q2 = min(1.0, vt / v_max) * q1
        with np.errstate(divide="ignore"):  # 3. anchor
            c = max(min(1.0, np.min(vj / np.abs(prev))), np.max(1.0 - A / np.abs(prev)), 0.0)
        qa = c * prev
        u = Jm @ qa
        if np.linalg.norm(u) > vt:
            lo = np.maximum(-A - (qa - prev), -vj - qa)
            hi = np.minimum(A - (qa - prev), vj - qa)
            g = Jm.T @ u
            D = np.where(g > 1e-6, np.minimum(lo, 0), np.where(g < -1e-6, np.maximum(hi, 0), 0.0))
            w = Jm @ D
            # smallest λ ∈ [0, 1] with |u + λ w| ≤ v_tcp, else the λ of the lowest speed: |u + λ w| is
            # convex in λ, so it falls on [0, λ_min]; bisect there
            def speed(lam, u=u, w=w):
                return np.linalg.norm(u + lam * w)

            lam_min = float(np.clip(-(u @ w) / (w @ w), 0.0, 1.0)) if w @ w > 0 else 0.0
            if speed(lam_min) > vt:
                lam = lam_min
            else:
                a, b = 0.0, lam_min
                for _ in range(60):
                    a, b = (a, 0.5 * (a + b)) if speed(0.5 * (a + b)) <= vt else (0.5 * (a + b), b)
                lam = b
            qa = qa + lam * D
        delta, base = q2 - qa, qa - prev
        s3 = 1.0
        for j in range(6):
            if delta[j] > 0:
                s3 = min(s3, (A[j] - base[j]) / delta[j])
            elif delta[j] < 0:
                s3 = min(s3, (-A[j] - base[j]) / delta[j])
        out[i] = qa + max(s3, 0.0) * delta
    return out


@pytest.mark.parametrize("name", ["cell_safe", "ur5e_rated"])
def test_the_compiled_limiter_follows_its_documented_equations(name):
    rng = np.random.default_rng(1)
    profile = get_limit_profile(name)
    n = 300
    q = HOME + rng.uniform(-1.5, 1.5, (n, 6))
    qd_cmd = rng.uniform(-2, 2, (n, 6)) * rng.choice([0.01, 0.3, 1.0, 3.0], (n, 1))
    qvel_prev = rng.uniform(-1, 1, (n, 6)) * rng.choice([0.0, 0.1, 0.5, 2.0], (n, 1))  # some beyond the limits
    for dt in (0.1, 0.05, 1.0):
        out = limit_joint_velocity(q, qvel_prev, qd_cmd, dt, profile, P_TOOL0_TCP)
        assert np.allclose(out, _reference(q, qvel_prev, qd_cmd, dt, profile), atol=1e-5, rtol=0)


@pytest.mark.parametrize(
    "name,dt", [("cell_safe", 0.1), ("cell_safe", 0.05), ("ur5e_rated", 0.1), ("ur5e_rated", 0.05)]
)
def test_random_commands_never_break_the_limits(name, dt):
    profile = get_limit_profile(name)
    vj, aj, vt = np.asarray(profile.joint_speed), np.asarray(profile.joint_acceleration), profile.tcp_speed
    limiter = JointLimiter(profile, P_TOOL0_TCP)
    rng = np.random.default_rng(2)
    n, steps = 256, 500
    q = HOME + rng.uniform(-0.5, 0.5, (n, 6))
    qvel = np.zeros((n, 6))
    cmd = np.zeros((n, 6))
    tcp_max = joint_max = acc_max = 0.0
    for _ in range(steps):
        # commands up to twice the joint limit, held for a while so that the limits are reached
        new = rng.random(n) < 0.15
        cmd[new] = rng.uniform(-2, 2, (new.sum(), 6)) * vj
        qvel_new = limiter(q, qvel, cmd, dt)
        q_new = q + qvel_new * dt
        tcp_max = max(tcp_max, (np.linalg.norm(_fk_tcp(q_new) - _fk_tcp(q), axis=1) / dt).max())
        joint_max = max(joint_max, (np.abs(qvel_new) / vj).max())
        acc_max = max(acc_max, (np.abs(qvel_new - qvel) / dt - aj).max())
        q, qvel = q_new, qvel_new
    assert tcp_max <= vt * 1.02 + 1e-3
    assert tcp_max > 0.9 * vt  # the TCP limit binds
    assert joint_max <= 1.0 + 1e-12
    assert acc_max <= 1e-9


def test_a_command_within_the_limits_passes_unchanged():
    profile = get_limit_profile()
    rng = np.random.default_rng(3)
    n, dt = 64, 0.1
    q = HOME + rng.uniform(-0.3, 0.3, (n, 6))
    qvel_prev = rng.uniform(-0.02, 0.02, (n, 6))
    qd_cmd = qvel_prev + rng.uniform(-0.05, 0.05, (n, 6))  # |Δq̇| ≤ 0.05 < 1.4 · 0.1; TCP ≪ 0.25 m/s
    out = limit_joint_velocity(q, qvel_prev, qd_cmd, dt, profile, P_TOOL0_TCP)
    assert np.array_equal(out, qd_cmd) or np.allclose(out, qd_cmd, rtol=0, atol=1e-15)


@pytest.mark.parametrize("dt", [0.1, 2.0])  # acceleration binds / joint or TCP speed binds
def test_from_rest_a_binding_limit_keeps_the_direction(dt):
    profile = get_limit_profile()
    rng = np.random.default_rng(4)
    n = 128
    q = HOME + rng.uniform(-0.5, 0.5, (n, 6))
    qd_cmd = rng.uniform(-3, 3, (n, 6))
    out = limit_joint_velocity(q, np.zeros((n, 6)), qd_cmd, dt, profile, P_TOOL0_TCP)
    cos = np.sum(out * qd_cmd, axis=1) / np.linalg.norm(out, axis=1) / np.linalg.norm(qd_cmd, axis=1)
    assert np.allclose(cos, 1.0, atol=1e-12)
    # and one limit is reached exactly
    vj, aj = np.asarray(profile.joint_speed), np.asarray(profile.joint_acceleration)
    ratio = np.maximum.reduce([np.max(np.abs(out) / vj, axis=1), np.max(np.abs(out) / (aj * dt), axis=1),
                               tcp_speed(q, out, P_TOOL0_TCP) / profile.tcp_speed])
    assert np.allclose(ratio, 1.0, atol=1e-9)


def test_after_switching_to_a_slower_profile_the_arm_decelerates_at_the_acceleration_limit():
    fast, slow = get_limit_profile("ur5e_rated"), get_limit_profile("cell_safe")
    dt, n = 0.1, 32
    rng = np.random.default_rng(5)
    q = HOME + rng.uniform(-0.3, 0.3, (n, 6))
    qvel = rng.uniform(-1, 1, (n, 6)) * 3.0
    A = np.asarray(slow.joint_acceleration) * dt
    for _ in range(40):
        new = limit_joint_velocity(q, qvel, qvel, dt, slow, P_TOOL0_TCP)  # keep commanding the old speed
        assert np.all(np.abs(new - qvel) <= A + 1e-12)
        q, qvel = q + new * dt, new
    assert np.all(np.abs(qvel) <= np.asarray(slow.joint_speed) + 1e-12)
    assert tcp_speed(q, qvel, P_TOOL0_TCP).max() <= slow.tcp_speed * 1.02
    assert fast.tcp_speed > slow.tcp_speed


def test_bad_shapes_are_rejected():
    profile = get_limit_profile()
    with pytest.raises(ValueError, match=r"\(N, 6\)"):
        limit_joint_velocity(np.zeros((4, 5)), np.zeros((4, 5)), np.zeros((4, 5)), 0.1, profile, P_TOOL0_TCP)
    with pytest.raises(ValueError, match="shapes differ"):
        limit_joint_velocity(np.zeros((4, 6)), np.zeros((3, 6)), np.zeros((4, 6)), 0.1, profile, P_TOOL0_TCP)
