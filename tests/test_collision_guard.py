"""The collision guard (``EnvConfig.collision_guard``): a command that would drive the hand into the object
is stopped, braked within the motion-limit profile, before the contact; off, the same commands collide."""

import numpy as np
import pytest

from karl.errors import ConfigError


def _ram(guard: bool, n: int = 4, steps: int = 80):
    """Envs whose arm is driven straight at the (static) object's centre at 0.2 m/s, the gripper open; returns
    the env, the step each env first collided at (−1: never) and its closest TCP–object distance (m)."""
    from karl.sim.kinematics import dls_joint_velocities, tcp_jacobian
    from karl.task.config import load_env_config
    from karl.task.env import BatchedEnv

    cfg = load_env_config().replace(object="soda can", judge="kinematic", motions={"static": 1.0}, start="home",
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
        speed = np.linalg.norm(sim.qvel, axis=1)
        assert (speed < 1e-6).all(), speed  # and it is standing still there
    finally:
        sim.close()
        sim_off.close()


@pytest.mark.parametrize("radius", [0.0, -0.1, 1.5])
def test_bad_guard_settings_are_refused(radius):
    from karl.task.config import load_env_config

    with pytest.raises(ConfigError, match="collision_guard_radius"):
        load_env_config().replace(collision_guard=True, collision_guard_radius=radius)
