"""Scene assembly: compiles, simulates cleanly, matches the UR5e's published kinematics."""

import mujoco
import numpy as np
import pytest
from scipy.stats import qmc

from karl.objects import primitive_object
from karl.sim.config import SceneConfig
from karl.sim.kinematics import dh_fk, solve_ik
from karl.sim.robot import gripper_geometry
from karl.sim.scene import build_scene


@pytest.mark.parametrize("scene", ["simple", "complex"])
@pytest.mark.parametrize("mode", ["kinematic", "physics"])
def test_scene_compiles_and_steps_without_warnings(scene, mode):
    model, info = build_scene(primitive_object("cylinder"), SceneConfig(scene=scene, visual=False), mode=mode)
    data = mujoco.MjData(model)
    data.qpos[:] = info.home_qpos
    data.qpos[info.object_qpos_adr : info.object_qpos_adr + 3] = [0.55, 0.0, 0.06]
    halton = qmc.Halton(d=model.nu, seed=0)
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    lo = np.where(model.actuator_ctrllimited, lo, -0.2)
    hi = np.where(model.actuator_ctrllimited, hi, 0.2)
    for _ in range(int(1.0 / model.opt.timestep) // 10):
        data.ctrl[:] = lo + halton.random(1)[0] * (hi - lo)
        mujoco.mj_step(model, data, nstep=10)
    assert all(w.number == 0 for w in data.warning), [w.number for w in data.warning]
    assert np.all(np.isfinite(data.qpos))


def test_no_contacts_at_home():
    model, info = build_scene(primitive_object("cylinder"), SceneConfig(scene="complex", visual=False))
    data = mujoco.MjData(model)
    data.qpos[:] = info.home_qpos
    data.qpos[info.object_qpos_adr : info.object_qpos_adr + 3] = [0.55, 0.0, 0.06]
    mujoco.mj_forward(model, data)
    assert data.ncon == 0


def test_forward_kinematics_matches_published_dh_within_1mm():
    model, info = build_scene(primitive_object("box"), SceneConfig(visual=False))
    data = mujoco.MjData(model)
    tool0 = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "tool0")
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.uniform(-np.pi, np.pi, 6)
        data.qpos[info.arm_qpos_adr] = q
        mujoco.mj_kinematics(model, data)
        T = dh_fk(q[None])[0]
        assert np.linalg.norm(data.site_xpos[tool0] - T[:3, 3]) < 1e-3
        assert np.abs(data.site_xmat[tool0].reshape(3, 3) - T[:3, :3]).max() < 1e-6


def test_gripper_geometry_matches_2f85_stroke():
    geo = gripper_geometry()
    assert geo.max_opening == pytest.approx(0.085, abs=0.002)  # 85 mm stroke
    assert geo.opening(geo.slide_travel) < 0.003  # closes fully


def test_home_pose_points_tcp_down_above_workspace_centre():
    model, info = build_scene(primitive_object("box"), SceneConfig(visual=False))
    data = mujoco.MjData(model)
    data.qpos[:] = info.home_qpos
    mujoco.mj_kinematics(model, data)
    assert np.allclose(data.site_xpos[info.tcp_site], [0.55, 0.0, 0.60], atol=1e-3)
    z_axis = data.site_xmat[info.tcp_site].reshape(3, 3)[:, 2]
    assert z_axis[2] < -0.999


def test_ik_round_trip():
    rng = np.random.default_rng(1)
    q0 = np.array([-0.2448, -1.4567, 1.2717, -1.3858, -1.5708, -0.2448])
    q_goal = q0 + rng.uniform(-0.3, 0.3, 6)
    q, err = solve_ik(dh_fk(q_goal[None])[0], q0)
    assert err < 1e-5
    assert np.allclose(dh_fk(q[None])[0], dh_fk(q_goal[None])[0], atol=1e-5)


@pytest.mark.parametrize("scene", ["simple", "complex"])
def test_pan_link_exclusion_changes_no_collision_verdict(scene):
    """The world–shoulder exclusion is exact: over random arm configurations (full joint ranges, many
    in collision) the collision flags with and without it are the same, and the premise check refuses
    a table raised into the pan link's sweep."""
    from karl.sim.collisions import collide_batch
    from karl.sim.scene import PAN_LINK, build_spec, pan_link_clear_of_static

    obj = primitive_object("cylinder")
    model, info = build_scene(obj, SceneConfig(object="cylinder", scene=scene, visual=False))
    spec, _ = build_spec(obj, SceneConfig(object="cylinder", scene=scene, visual=False))
    plain = spec.compile()  # the scene without the exclusion
    assert model.nexclude == plain.nexclude + 1 and pan_link_clear_of_static(plain)
    rng = np.random.default_rng(0)
    n = 3000
    Q = np.tile(info.home_qpos, (n, 1))
    Q[:, info.arm_qpos_adr] = rng.uniform(-np.pi, np.pi, (n, 6))
    # half of them with the shoulder pan swept while the rest stays at home (the link's own sweep)
    Q[: n // 2, info.arm_qpos_adr[1:]] = info.home_qpos[info.arm_qpos_adr[1:]]
    flags = [collide_batch(m, mujoco.MjData(m), Q, info.geom_is_pad, info.geom_is_object, np.zeros(n, bool))
             for m in (model, plain)]
    assert flags[0].sum() > n // 10  # the random half collides often
    np.testing.assert_array_equal(flags[0], flags[1])
    # a table top raised to z = 0.15 m cuts the pan link's sweep (0.099-0.234 m): no exclusion then
    table = mujoco.mj_name2id(plain, mujoco.mjtObj.mjOBJ_GEOM, "table")
    plain.geom_pos[table, 2] = 0.15 - plain.geom_size[table, 2]
    assert not pan_link_clear_of_static(plain)
    assert mujoco.mj_name2id(plain, mujoco.mjtObj.mjOBJ_BODY, PAN_LINK) >= 0
