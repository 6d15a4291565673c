"""Perception without ground truth in the live loop: the robot model seen from a live camera's
intrinsics and mount, the sensor mask as the live default, and its pose accuracy on the sim backend."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from karl.errors import KarlError
from karl.grasping import load_target
from karl.perception.depth_segmentation import RobotDepthRenderer
from karl.perception.metrics import object_symmetry, rotation_error
from karl.robot.agent import make_perception
from karl.robot.camera import CameraIntrinsics
from karl.robot.robot_view import RobotModelView
from karl.robot.session import run_live
from karl.robot.sim import SimCamera, SimWorld

Q_OFFSET = np.array([0.3, -0.2, 0.3, -0.6, 0.2, 0.4])  # rad: an arm pose with a link near the view


@pytest.fixture(scope="module")
def world():
    obj = load_target("soda_can")
    w = SimWorld(obj, seed=1)
    cam = SimCamera(w, noise=False)
    yield obj, w, cam
    cam.close()


def _robot_depth(w: SimWorld, cam: SimCamera, q: np.ndarray, width: float) -> tuple[np.ndarray, object]:
    w.q, w.width = q, width
    w._write_qpos()
    frame = cam.read()
    return RobotDepthRenderer(cam._cam, w.data)(frame), frame


def test_robot_view_with_the_model_camera_renders_what_the_simulator_sees(world):
    obj, w, cam = world
    ref, frame = _robot_depth(w, cam, w.robot_cfg.arm.home + Q_OFFSET, 0.03)
    view = RobotModelView(obj, cam.intrinsics, cam.T_flange_cam)
    view.set_state(w.q, w.width)
    assert np.abs(view.T_world_cam() - cam._cam.T_world_cam(w.data)).max() < 1e-9
    got = view(frame)
    assert (ref > 0).sum() > 2000
    assert np.array_equal(got > 0, ref > 0) and np.abs(got - ref).max() < 1e-6
    view.set_state(w.q, 0.085)  # the fingers open: another hand image
    assert ((view(frame) > 0) != (ref > 0)).sum() > 100
    view.close()


def test_robot_view_resamples_to_a_real_cameras_off_centre_intrinsics(world):
    obj, w, cam = world
    ref, frame = _robot_depth(w, cam, w.robot_cfg.arm.home + Q_OFFSET, 0.03)
    i = cam.intrinsics
    K = np.array(i.K, float)
    K[0, 2] += 10.0  # principal point 10 px right and 6 px down on an image 20 x 12 px larger
    K[1, 2] += 6.0
    live = CameraIntrinsics(i.width + 20, i.height + 12, K, i.near, i.far, "L515")
    view = RobotModelView(obj, live, cam.T_flange_cam)
    view.set_state(w.q, w.width)
    got = view(frame)
    assert got.shape == (i.height + 12, i.width + 20)
    inner = got[6 : 6 + i.height, 10 : 10 + i.width]  # the same rays as the model camera's pixels
    assert np.array_equal(inner > 0, ref > 0)
    both = (inner > 0) & (ref > 0)
    assert np.abs(inner[both] - ref[both]).max() < 1e-5
    with pytest.raises(KarlError, match="positive fx"):
        RobotModelView(obj, dataclasses.replace(live, K=np.zeros((3, 3))), cam.T_flange_cam)
    view.close()


@pytest.mark.parametrize("name", ["soda_can", "cereal_box"])
def test_sensor_mask_tracks_a_slow_object_within_5mm_and_5deg(name):
    obj = load_target(name)
    w = SimWorld(obj, seed=1, motion="linear")
    cam = SimCamera(w)
    meta = {"intrinsics": cam.intrinsics.as_dict(), "T_flange_cam": cam.T_flange_cam.tolist()}
    perc = make_perception(obj, meta)  # no segmentation targets: a real camera's description
    assert perc.mask == "sensor"
    pos, rot, tracked = [], [], 0
    for k in range(12):
        w.advance_to(w.t + 0.1)
        frame = dataclasses.replace(cam.read(), T_world_cam=w.T_world_flange(w.q) @ cam.T_flange_cam)
        assert frame.geom_ids is not None  # ... which perception never reads
        perc.observe_robot(w.q, w.width)
        if k == 0:
            assert perc.start(frame, name.replace("_", " ")).ok
        s = perc.step(frame)
        if s.T_world_obj is not None:
            tracked += 1
            pos.append(np.linalg.norm(s.T_world_obj[:3, 3] - w.T_world_obj[:3, 3]))
            rot.append(np.rad2deg(rotation_error(s.T_world_obj, w.T_world_obj, object_symmetry(obj))))
    perc.close()
    cam.close()
    assert tracked == 12
    assert np.median(pos) < 0.005 and np.median(rot) < 5.0


def test_live_session_grasps_with_the_sensor_mask_by_default(tmp_path):
    s = run_live("grab the cereal box", seed=1, max_time=12.0, record=tmp_path / "s.npz")
    assert s["outcome"] == "grasped", s
    from karl.robot.record import read_session

    meta = read_session(tmp_path / "s.npz").meta
    assert meta["perception"] == {"mask": "sensor"}
    from karl.robot.replay import replay_session

    assert replay_session(tmp_path / "s.npz")["identical"]


def test_ground_truth_mask_needs_the_simulated_camera():
    obj = load_target("soda_can")
    meta = {"intrinsics": CameraIntrinsics(64, 48, np.eye(3), 0.1, 2.0).as_dict(), "T_flange_cam": np.eye(4)}
    with pytest.raises(KarlError, match="only the simulated camera"):
        make_perception(obj, meta, mask="gt")
    with pytest.raises(KarlError, match="mask source"):
        make_perception(obj, meta, mask="segmentation")
    with pytest.raises(KarlError, match="--mask sensor with a real camera"):
        run_live("soda can", backend="rtde", camera="realsense", host="192.0.2.1", mask="gt")
