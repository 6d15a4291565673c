"""The collision guard (``EnvConfig.collision_guard``): a command that would drive the hand into the object
is braked, within the motion-limit profile, before the contact; off, the same commands collide.  Braking
follows the object's estimated motion: in front of a moving object the hand backs off with it."""

import numpy as np
import pytest

from karl.errors import ConfigError


def _ram(guard: bool, n: int = 4, steps: int = 80, motion: str = "static"):
    """Envs whose arm is driven straight at the object's centre at 0.2 m/s, the gripper open; returns
    the env, the step each env first collided at (−1: never) and its closest TCP–object distance (m).  The
    object moves with ``motion``; ``static`` keeps it still."""
    from karl.sim.kinematics import dls_joint_velocities, tcp_jacobian
    from karl.task.config import load_env_config
    from karl.task.env import BatchedEnv

    cfg = load_env_config().replace(object="soda can", judge="kinematic", motions={motion: 1.0}, start="home",
                                    object_start="near", collision_guard=guard)
    sim = BatchedEnv(n, cfg, seed=5)
    first = np.full(n, -1)
    closest = np.full(n, np.inf)
    for k in range(steps):
        T_tcp = sim._frames()[1]
        d = sim.T_world_obj_true[:, :3, 3] - T_tcp[:, :3, 3]
        closest = np.minimum(closest, np.linalg.norm(d, axis=1))
        twist = np.zeros((n, 6))
        twist[:, :3] = 0.2 * d / np.linalg.norm(d, axis=1, keepdims=True)
        qd = dls_joint_velocities(tcp_jacobian(sim.q, sim.T_tool0_tcp), twist)
        a = np.zeros((n, 7))
        a[:, :6] = np.clip(qd / sim.cmd_scale, -1, 1)
        a[:, 6] = -1.0  # stay open
        sim.step(a)
        first[(first < 0) & sim.collision] = k
        if (first >= 0).all():
            break
    return sim, first, closest


def test_the_guard_stops_the_hand_before_the_object():
    sim_off, first_off, _ = _ram(False)
    assert (first_off >= 0).all(), first_off  # unguarded, every hand runs into the can
    sim, first, closest = _ram(True)
    try:
        assert (first < 0).all(), first  # guarded: no contact in 80 steps (4 s)
        assert (sim.guard_steps > 0).all()
        # the hand stopped close to the can, not far away: within 12 cm of its centre (the TCP sits between
        # the fingers, so the palm meets the can's 3.3 cm radius at about 8–10 cm)
        assert (closest < 0.12).all(), closest
        # and it holds there: braking means following the object's estimated motion, for a static can the
        # EKF's velocity noise (mm/s)
        assert (sim.tcp_speed < 0.01).all(), sim.tcp_speed
    finally:
        sim.close()
        sim_off.close()


def test_the_guard_follows_a_moving_object():
    """The same ramming command, held for 6 s, at a can moving at 6 cm/s: unguarded every hand hits it within
    1.8 s; guarded, the hand brakes to the can's estimated motion and follows it, so at least half never touch
    it and the others much later (when the can turns at its box's wall, the EKF's velocity lags the turn by a
    few steps, and a hand pressed up to the margin is run into)."""
    sim_off, first_off, _ = _ram(False, n=8, motion="linear_6cm", steps=120)
    sim, first, closest = _ram(True, n=8, motion="linear_6cm", steps=120)
    try:
        assert (first_off >= 0).all() and first_off.max() <= 36, first_off
        assert (first < 0).sum() >= 4, first
        assert ((first < 0) | (first > first_off + 10)).all(), (first, first_off)
        assert (sim.guard_steps > 0).all() and (closest < 0.12).all(), closest
    finally:
        sim.close()
        sim_off.close()


@pytest.mark.parametrize("radius", [0.0, -0.1, 1.5])
def test_bad_guard_settings_are_refused(radius):
    from karl.task.config import load_env_config

    with pytest.raises(ConfigError, match="collision_guard_radius"):
        load_env_config().replace(collision_guard=True, collision_guard_radius=radius)
