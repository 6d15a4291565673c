"""Detector and mask tracker from segmentation: masks, loss reasons (out of view, occluded, depth range)."""

import numpy as np
import pytest

from karl.errors import KarlError
from karl.geometry import make_T
from karl.perception.mask import SegmentationDetector, SegmentationMaskTracker, mask_box
from karl.perception.protocols import Detector, MaskTracker, Reason
from karl.perception.rendered import NOT_STARTED, RenderedPerception

RNG = np.random.default_rng(0)


def _pose(p):
    return make_T(np.asarray(p, float), np.array([1.0, 0, 0, 0]))


def _in_view(sim):
    c = sim.view_centre()
    return _pose([c[0], c[1], sim.obj.rest_height])


def test_detector_finds_the_named_target(sims):
    sim, _ = sims
    sim.set_state(_in_view(sim))
    f = sim.render(RNG)
    det = SegmentationDetector(sim.targets(), known={"box": ("blue block",), "coffee cup": ("mug",)})
    assert isinstance(det, Detector)
    d = det.detect(f, "robot, grab that blue block")
    assert d.ok and d.name == "box" and d.mask.sum() >= d.n_pixels > 300
    u0, v0, u1, v1 = d.box
    assert d.mask[v0 : v1 + 1, u0 : u1 + 1].sum() == d.mask.sum()
    # known but not in this scene: typed result; unknown: error listing candidates
    assert det.detect(f, "the mug").reason == Reason.NOT_IN_SCENE
    with pytest.raises(KarlError, match="coffee cup"):
        det.detect(f, "grab the banana")


def test_mask_tracker_follows_and_reports_loss_reasons(sims):
    sim, complex_sim = sims
    trk = SegmentationMaskTracker(sim.targets())
    assert isinstance(trk, MaskTracker)
    assert trk.update(sim.render(RNG)).reason == Reason.NOT_INITIALISED
    sim.set_state(_in_view(sim))
    f = sim.render(RNG)
    det = SegmentationDetector(sim.targets()).detect(f, "box")
    m = trk.init(f, det)
    assert not m.lost and m.n_pixels > 300
    # out of view: camera turned away
    q = sim.home.copy()
    q[0] += 1.2
    sim.set_state(_in_view(sim), q)
    m = trk.update(sim.render(RNG))
    assert m.lost and m.reason == Reason.NOT_IN_VIEW and trk.lost_frames == 1
    # leaving the image: only a sliver inside
    c = sim.view_centre()
    for dy in np.arange(0.2, 0.8, 0.005):
        sim.set_state(_pose([c[0], c[1] + dy, sim.obj.rest_height]))
        m = trk.update(sim.render(RNG))
        if 0 < m.n_mask < trk.cfg.min_pixels:
            break
    assert m.reason == Reason.TOO_FEW_PIXELS
    # too close for the depth sensor: object just in front of the lens
    T_wc = sim.T_world_cam()
    sim.set_state(_pose(T_wc[:3, 3] + 0.085 * T_wc[:3, 2]))  # near face at ~4 cm < near = 7 cm
    m = trk.update(sim.render(RNG))
    assert m.lost and m.reason == Reason.DEPTH_OUT_OF_RANGE and m.n_mask > 1000
    # back in view
    sim.set_state(_in_view(sim))
    assert not trk.update(sim.render(RNG)).lost and trk.lost_frames == 0
    assert mask_box(np.zeros((4, 4), bool)) is None


def test_occlusion_by_the_wall_is_a_loss(sims):
    sim, complex_sim = sims
    q = sim.home.copy()
    q[0] += 0.5
    T = _pose([0.6, 0.6, 0.05])  # behind the wall of the complex scene, as seen from this camera
    trk = {}
    for s in (sim, complex_sim):
        s.set_state(_in_view(s))
        f = s.render(RNG)
        t = SegmentationMaskTracker(s.targets())
        t.init(f, SegmentationDetector(s.targets()).detect(f, "box"))
        s.set_state(T, q)
        trk[s] = t.update(s.render(RNG))
    assert not trk[sim].lost
    assert trk[complex_sim].lost and trk[complex_sim].reason == Reason.NOT_IN_VIEW


def test_camera_looking_away_at_start_is_a_typed_result(sims):
    sim, _ = sims
    q = sim.home.copy()
    q[0] += 1.2
    sim.set_state(_in_view(sim), q)
    f = sim.render(RNG)
    per = RenderedPerception(sim.obj, sim.targets())
    d = per.start(f, "box")
    assert not d.ok and d.reason == Reason.NOT_IN_VIEW and d.mask is None
    step = per.step(f)
    assert step.status == NOT_STARTED and step.T_cam_obj is None
    # the start succeeds once the camera sees the object
    sim.set_state(_in_view(sim))
    f = sim.render(RNG)
    assert per.start(f, "box").ok
    assert per.step(f).T_cam_obj is not None
