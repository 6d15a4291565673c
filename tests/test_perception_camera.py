"""Wrist camera: rendering, depth noise model, back-projection, OpenGL error message."""

import numpy as np
import pytest

from karl.geometry import make_T
from karl.objects import primitive_object
from karl.perception.camera import (
    _gl_help,
    apply_depth_noise,
    backproject,
    backproject_world,
    project,
)
from karl.perception.evaluate import PerceptionSim
from karl.sim.config import DepthNoiseConfig, load_camera_config


@pytest.fixture(scope="module")
def sim():
    s = PerceptionSim(primitive_object("box"), noise=False)
    yield s
    s.close()


def _place_box(sim, xy=(0.0, 0.0)):
    c = sim.view_centre()
    T = make_T(np.array([c[0] + xy[0], c[1] + xy[1], sim.obj.rest_height]), np.array([1.0, 0, 0, 0]))
    sim.set_state(T)
    return T


def test_render_shapes_intrinsics_and_segmentation(sim):
    _place_box(sim)
    f = sim.render(np.random.default_rng(0))
    cam = load_camera_config()
    assert f.depth.shape == (cam.height, cam.width) and f.depth.dtype == np.float32
    assert f.geom_ids.shape == f.depth.shape and f.geom_ids.dtype == np.int32
    assert f.rgb is None and f.render_ms > 0
    np.testing.assert_allclose(f.K, cam.K)
    mask = np.isin(f.geom_ids, sim.geom_ids)
    assert mask.sum() > 300
    # the table fills the background: every pixel off the robot/object has depth in range
    assert (f.depth[~mask] > 0).mean() > 0.8


def test_backprojection_recovers_the_box_in_world(sim):
    T = _place_box(sim)
    f = sim.render(np.random.default_rng(0))
    mask = np.isin(f.geom_ids, sim.geom_ids)
    P = backproject_world(f.depth, f.K, f.T_world_cam, mask)
    hx, hy, hz = sim.obj.extent
    local = P - T[:3, 3]
    assert np.all(np.abs(local) < np.array([hx, hy, hz]) + 0.004)
    # most of what the camera sees from above is the top face at z = 2 hz
    assert np.median(P[:, 2]) == pytest.approx(2 * hz, abs=0.003)
    # projecting the camera-frame points gives back their pixels
    Pc, uv = backproject(f.depth, f.K, mask, return_pixels=True)
    np.testing.assert_allclose(project(Pc, f.K), uv, atol=1e-6)


def test_colour_render_on_request(sim):
    _place_box(sim)
    f = sim.camera.render(sim.data, rgb=True)
    assert f.rgb.shape == f.depth.shape + (3,) and f.rgb.dtype == np.uint8
    assert f.rgb.std() > 5


def test_depth_noise_grows_with_distance_and_drops_edges_and_range():
    cam = load_camera_config()
    noise = DepthNoiseConfig(enabled=True, base=0.001, quad=0.004, edge_dropout=1.0, edge_jump=0.02)
    rng = np.random.default_rng(0)
    d = np.full((100, 100), 0.4, np.float32)
    d[:, 50:] = 1.5  # a depth edge at column 50
    d[0, 0] = 0.03  # closer than the near limit
    d[0, 1] = 5.0  # beyond the far limit
    d[0, 2] = np.nan
    out = apply_depth_noise(d, noise, rng, near=cam.near, far=cam.far)
    assert out[0, 0] == 0 and out[0, 1] == 0 and out[0, 2] == 0
    assert np.all(out[:, 49:51] == 0)  # both sides of the jump dropped (dropout = 1)
    near_s = out[5:, 10:40].std()
    far_s = out[5:, 60:90].std()
    assert near_s == pytest.approx(0.001 + 0.004 * 0.16, rel=0.15)
    assert far_s == pytest.approx(0.001 + 0.004 * 2.25, rel=0.15)
    off = apply_depth_noise(
        d, DepthNoiseConfig(False, 0.001, 0.004, 1.0, 0.02), rng, near=cam.near, far=cam.far
    )
    assert off[10, 10] == np.float32(0.4) and off[10, 49] == np.float32(0.4)


def test_backproject_handles_empty_and_nan_depth():
    K = load_camera_config().K
    assert backproject(np.zeros((240, 320), np.float32), K).shape == (0, 3)
    assert backproject(np.full((240, 320), np.nan, np.float32), K).shape == (0, 3)
    with pytest.raises(ValueError):
        backproject(np.zeros((240, 320)), K, np.zeros((10, 10), bool))


def test_gl_error_names_the_variable_and_packages():
    msg = str(_gl_help(RuntimeError("no display")))
    assert "MUJOCO_GL" in msg and "libegl1" in msg and "libosmesa6" in msg and "libgl1-mesa-dri" in msg


def test_mesh_objects_are_seen_through_their_visual_mesh(tmp_path):
    """A registry-like object (convex collision part + visual mesh): the camera hides group 1."""
    import dataclasses

    import trimesh

    from karl.objects.spec import GeomPart
    from karl.perception.camera import _collision_group_duplicates_visuals

    vis = trimesh.creation.cylinder(radius=0.03, height=0.1, sections=32)
    coll = trimesh.creation.box((0.08, 0.08, 0.1))  # a collision hull visibly larger than the visual
    vis.export(tmp_path / "vis.obj")
    coll.export(tmp_path / "coll.obj")
    spec = dataclasses.replace(
        primitive_object("cylinder"),
        name="meshy",
        parts=(
            GeomPart("mesh", mesh_file=tmp_path / "coll.obj"),
            GeomPart("mesh", mesh_file=tmp_path / "vis.obj", visual_only=True),
        ),
        render_mesh=tmp_path / "vis.obj",
        rest_height=0.05,
        extent=(0.03, 0.03, 0.05),
    )
    s = PerceptionSim(spec, noise=False)
    try:
        assert _collision_group_duplicates_visuals(s.model)
        T = _place_box(s)
        f = s.render(np.random.default_rng(0))
        P = backproject_world(f.depth, f.K, f.T_world_cam, np.isin(f.geom_ids, s.geom_ids))
        r = np.hypot(*(P[:, :2] - T[:2, 3]).T)
        assert len(P) > 100 and r.max() < 0.034  # the round visual, not the 8 cm box hull
    finally:
        s.close()
