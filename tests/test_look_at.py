"""The look-at servo that looks for a lost object (``lost_control = "look_at"``): its twist law, and the env
turning the wrist camera onto the EKF mean while the pose is lost, the gripper held open."""

import numpy as np
import pytest


def _axis_angle_to(T_world_cam: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Angle (rad) between each camera's optical axis (OpenCV +z) and the line of sight to ``p``."""
    u = p - T_world_cam[:, :3, 3]
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return np.arccos(np.clip(np.einsum("ni,ni->n", T_world_cam[:, :3, 2], u), -1.0, 1.0))


def test_look_at_twist_turns_the_axis_and_holds_the_standoff():
    from karl.estimation.recovery import LookAtGains, look_at_twist

    T = np.tile(np.eye(4), (3, 1, 1))  # cameras at the origin looking along world +z
    look = np.array([[0.0, 0.3, 0.4], [0.0, 0.0, 0.9], [0.0, 0.0, 0.2]])
    sig = np.array([0.0, 0.1, np.nan])
    g = LookAtGains()
    tw = look_at_twist(T, np.zeros((3, 3)), look, np.zeros((3, 3)), sig, g)
    # env 0: the point is 36.9° off the axis towards +y, so ω is about −x (z × y = −x) and capped
    assert tw[0, 3] < 0 and abs(tw[0, 4]) < 1e-12 and abs(tw[0, 5]) < 1e-12
    assert np.linalg.norm(tw[0, 3:]) == pytest.approx(min(g.w_max, g.k_r * 0.6), rel=1e-9)
    # env 1: on the axis, 0.9 m away against a standoff of 0.30 + 0.1 = 0.40 m: straight towards it, capped
    np.testing.assert_allclose(tw[1], [0, 0, g.v_max, 0, 0, 0], atol=1e-12)
    # env 2: 0.2 m away; a NaN belief radius backs off to standoff_max: away from the point
    np.testing.assert_allclose(tw[2, :3], [0, 0, -g.v_max], atol=1e-12)
    # the TCP 10 cm ahead of the camera picks up ω × r
    tw_tcp = look_at_twist(T[:1], np.array([[0.0, 0.0, 0.1]]), look[:1], np.zeros((1, 3)), sig[:1], g)
    np.testing.assert_allclose(tw_tcp[0, :3] - tw[0, :3], np.cross(tw[0, 3:], [0, 0, 0.1]), atol=1e-12)
    with pytest.raises(Exception, match="standoff"):
        LookAtGains(standoff_min=0.5, standoff_max=0.3).validate()


def _lost_env(lost_control: str, n: int = 4):
    """Envs whose object is blacked out for the whole test and whose EKF mean sits 12 cm beside the object
    (sideways in the world), so the camera must turn to look at it."""
    from karl.task.config import load_env_config
    from karl.task.env import BatchedEnv

    cfg = load_env_config().replace(object="soda can", judge="kinematic", lost_control=lost_control,
                                    lost_target="view", motions={"linear_3cm": 1.0}, start="home",
                                    object_start="near")
    sim = BatchedEnv(n, cfg, seed=3)
    sim.blackout[:, 0], sim.blackout[:, 1] = 0.0, 1e9
    T = sim.T_world_obj_true.copy()
    T[:, 1, 3] += 0.12
    sim.set_estimate(np.arange(n), T)
    return sim


@pytest.mark.parametrize("lost_control", ["look_at", "policy"])
def test_env_looks_at_the_belief_while_lost(lost_control):
    """With zero actions and closure requests, the servo turns every camera onto the EKF mean (from about
    10–22° off its axis to under 3°), holds it between the standoff bounds and keeps the gripper open; with
    ``lost_control = "policy"`` the same actions leave the arm where it is and the guard refuses the closure."""
    sim = _lost_env(lost_control)
    try:
        a = np.zeros((sim.n, 7))
        a[:, 6] = -1.0
        ang0 = _axis_angle_to(sim.T_world_cam(), sim.ekf.p)
        q0 = sim.q.copy()
        while not (sim.lost_time > sim.cfg.tracker_bridge_s).all():  # the tracker's bridge: the policy acts
            sim.step(a)
        np.testing.assert_allclose(sim.q, q0, atol=1e-9)
        a[:, 6] = 1.0  # from now on, ask to close at every step
        for _ in range(int(round(4.0 / sim.cfg.dt))):
            sim.step(a)
            if lost_control == "policy":
                break
        ang = _axis_angle_to(sim.T_world_cam(), sim.ekf.p)
        dist = np.linalg.norm(sim.ekf.p - sim.T_world_cam()[:, :3, 3], axis=1)
        if lost_control == "look_at":
            assert np.all(ang0 > np.radians(8)), np.degrees(ang0)
            assert np.all(ang < np.radians(3)), np.degrees(ang)
            lo, hi, _ = sim.cfg.look_at
            assert np.all((dist > lo - 0.03) & (dist < hi + 0.03)), dist
            assert sim.looking.all() and (sim.closures == 0).all() and (sim.phase == 0).all()
            assert sim.peak_tcp_speed.max() <= sim.profile.tcp_speed + 1e-6
        else:
            np.testing.assert_allclose(sim.q, q0, atol=1e-9)
            # the policy's request meets the premature-grasp guard instead (a stale estimate)
            assert not sim.looking.any() and (sim.closures == 0).all() and (sim.premature == 1).all()
    finally:
        sim.close()


def test_bad_look_at_settings_are_refused():
    from karl.errors import ConfigError, UnknownNameError
    from karl.task.config import load_env_config

    cfg = load_env_config()
    with pytest.raises(UnknownNameError, match="lost control"):
        cfg.replace(lost_control="search").validate()
    with pytest.raises(ConfigError, match="standoff"):
        cfg.replace(look_at=(0.6, 0.3, 1.0)).validate()
    with pytest.raises(ConfigError, match="look_at"):
        cfg.replace(look_at=(0.3, 0.5)).validate()


def test_eval_stage_runs_the_servo_when_asked():
    """``karl eval stage --lost-control look_at`` evaluates a policy with the tables' servo; left out, the
    policy's training setting (``policy`` for the shipped KARL) is kept.  The two differ on the same episodes."""
    from karl.eval.stage_eval import evaluate_stage

    kw = dict(curriculum="karl", episodes=16, n_envs=16, seed=7, judge="kinematic", objects="soda can")
    trained = evaluate_stage(5, **kw)
    servo = evaluate_stage(5, lost_control="look_at", **kw)
    assert trained["lost_control"] == "policy" and servo["lost_control"] == "look_at"
    assert trained["ever_lost_pct"] > 0.0  # the stage's blackouts do reach these episodes
    assert (trained["success_pct"], trained["median_time_to_grasp_s"]) != (servo["success_pct"],
                                                                           servo["median_time_to_grasp_s"])
