"""The target mask from sensor data: table plane, robot removal, depth clusters, the object's cluster."""

import dataclasses

import numpy as np
import pytest

from karl.errors import UnknownNameError
from karl.geometry import make_T
from karl.objects import primitive_object
from karl.perception.camera import valid_depth
from karl.perception.config import load_perception_config
from karl.perception.depth_segmentation import (
    ObjectShape,
    depth_clusters,
    fit_table_plane,
    mask_iou,
    robot_geoms,
    score_clusters,
)
from karl.perception.protocols import Detector, MaskTracker
from karl.perception.rendered import build_perception
from karl.sim.config import load_camera_config

CFG = load_perception_config().segmentation
NOISE = load_camera_config().depth_noise


def _in_view(sim, q=None):
    sim.set_state(np.eye(4), q)
    T = sim.T_world_cam()
    p = T[:3, 3] + T[:3, 2] * (-T[2, 3] / T[2, 2])  # where the optical axis meets the table
    return make_T(np.array([p[0], p[1], sim.obj.rest_height]), np.array([1.0, 0, 0, 0]))


def _camera_looking_down(height=0.6, tilt_deg=30.0):
    """T_world_cam (OpenCV: z forward) above the table, pitched ``tilt_deg`` from straight down."""
    a = np.deg2rad(tilt_deg)
    R = np.array([[1.0, 0, 0], [0, -np.cos(a), np.sin(a)], [0, -np.sin(a), -np.cos(a)]])
    return make_T(np.array([0.0, -0.2, height]), R)


def test_ransac_finds_the_table_not_a_box_top_and_absorbs_an_offset():
    rng = np.random.default_rng(0)
    Twc = _camera_looking_down()
    table = np.column_stack([rng.uniform(-0.3, 0.3, 400), rng.uniform(0.0, 0.4, 400), np.full(400, 0.008)])
    top = np.column_stack([rng.uniform(-0.1, 0.1, 1200), rng.uniform(0.1, 0.3, 1200), np.full(1200, 0.07)])
    P_world = np.concatenate([table, top])
    P_cam = (P_world - Twc[:3, 3]) @ Twc[:3, :3]  # world → camera frame
    plane = fit_table_plane(P_cam, Twc, CFG, NOISE, rng)
    assert plane.fitted  # the table sits 8 mm off the known height: RANSAC finds it there
    h_table, h_top = P_cam[:400] @ plane.n + plane.d, P_cam[400:] @ plane.n + plane.d
    assert np.abs(h_table).max() < 1e-6 and np.allclose(h_top, 0.062, atol=1e-6)
    assert not fit_table_plane(P_cam[400:], Twc, CFG, NOISE, rng).fitted  # no table in view: the known plane


def test_depth_clusters_split_at_depth_jumps():
    depth = np.full((40, 40), 0.5, np.float32)
    depth[:, 20:] = 0.6  # a 10 cm step inside one foreground block
    fg = np.zeros((40, 40), bool)
    fg[5:35, 5:35] = True
    fg[0, 0] = True  # a one-pixel speck
    labels, sizes = depth_clusters(depth, fg, CFG)
    assert list(sizes) == [450, 450, 1] and labels[10, 10] != labels[10, 30]
    assert labels[fg].min() == 0 and (labels[~fg] == -1).all()


def test_colour_decides_between_two_clusters_of_the_same_size():
    shape = ObjectShape.of(primitive_object("box"))
    labels = np.full((20, 40), -1, np.int32)
    labels[5:15, 2:12], labels[5:15, 22:32] = 0, 1
    v, u = np.nonzero(labels >= 0)
    P = np.column_stack([u * 0.003, v * 0.003, np.full(len(u), 0.5)])
    rgb = np.zeros((20, 40, 3), np.uint8)
    rgb[labels == 0] = (np.asarray(primitive_object("box").rgba[:3]) * 200).astype(np.uint8)
    rgb[labels == 1] = (30, 200, 60)
    s = score_clusters(labels, 2, P, np.column_stack([u, v]), shape, CFG, rgb=rgb)
    assert s[0].colour > 0.9 > 0.1 > s[1].colour and s[0].total > s[1].total
    s_no_rgb = score_clusters(labels, 2, P, np.column_stack([u, v]), shape, CFG)
    assert s_no_rgb[0].total == pytest.approx(s_no_rgb[1].total)  # without colour they tie


def test_sensor_mask_matches_the_segmentation_without_reading_it(sims):
    sim, _ = sims
    rng = np.random.default_rng(1)
    masks = sim.sensor_masks()
    assert isinstance(masks, Detector) and isinstance(masks, MaskTracker)
    sim.set_state(_in_view(sim))
    f = sim.render(rng)
    truth = sim.gt_mask(f) & valid_depth(f.depth)
    blind = dataclasses.replace(f, geom_ids=None)  # what a real camera gives
    det = masks.detect(blind, "box")
    assert det.ok and mask_iou(det.mask, truth) > 0.95
    fingers = np.isin(f.geom_ids, np.flatnonzero(robot_geoms(sim.model)))
    assert fingers.sum() > 500 and not (det.mask & fingers).any()  # the gripper is in view, not in the mask
    # the camera moves, the hand stays rigid with it: its depth is rendered once
    masks.init(blind, det)
    q = sim.home + np.array([0.05, -0.03, 0.03, 0.0, 0.04, 0.0])
    sim.set_state(_in_view(sim, q), q)
    f2 = dataclasses.replace(sim.render(rng), geom_ids=None)
    T_cam_obj = np.linalg.inv(f2.T_world_cam) @ _in_view(sim, q)
    m = masks.update(f2, prior_T_cam_obj=T_cam_obj)
    assert not m.lost and masks.robot_depth.renders == 1
    # a prediction far from the object: the cluster is not the tracked one (until a long loss)
    far = T_cam_obj.copy()
    far[:3, 3] += [0.3, 0.0, 0.0]
    assert masks.update(f2, prior_T_cam_obj=far).lost
    masks.lost_frames = masks.cfg.redetect_frames  # missed long enough: model-checked redetection
    assert not masks.update(f2, prior_T_cam_obj=far).lost


def test_shelf_and_wall_are_not_taken_for_the_object(sims):
    _, sim = sims
    rng = np.random.default_rng(2)
    q = sim.home.copy()
    q[0] += 0.5  # the shelf and the wall in view
    masks = sim.sensor_masks()
    sim.set_state(make_T(np.array([-1.0, -1.0, sim.obj.rest_height]), np.array([1.0, 0, 0, 0])), q)
    seg = masks.segment(sim.render(rng))
    assert seg.mask is None and len(seg.scores) >= 2  # clusters remain, none fits the box
    sim.set_state(_in_view(sim, q), q)
    f = sim.render(rng)
    seg = masks.segment(f)
    assert mask_iou(seg.mask, sim.gt_mask(f) & valid_depth(f.depth)) > 0.9


def test_build_perception_names_the_mask_sources(sims):
    sim, _ = sims
    with pytest.raises(UnknownNameError, match="gt, sensor"):
        build_perception(sim.obj, "segmentation", camera=sim.camera, data=sim.data)
