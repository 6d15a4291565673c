"""Frame-to-frame ICP tracking, fitness collapse, and the rendered loop with loss and reacquisition."""

import numpy as np
import pytest

from karl.geometry import invert, make_T, quat_to_mat, rotvec_to_quat
from karl.objects import primitive_object
from karl.perception.evaluate import PATTERNS, PerceptionSim, run_trajectory, summarise
from karl.perception.metrics import object_symmetry, rotation_error, translation_error
from karl.perception.protocols import PoseTracker, Reason
from karl.perception.rendered import (
    MASK_LOST,
    REGISTERED_COLD,
    REGISTERED_SEEDED,
    TRACKED,
    RenderedPerception,
)
from karl.perception.tracking import IcpPoseTracker


@pytest.fixture(scope="module")
def sims():
    out = {n: PerceptionSim(primitive_object(n)) for n in ("box", "cylinder")}
    yield out
    for s in out.values():
        s.close()


@pytest.mark.parametrize(
    "name, pattern", [("box", "linear_3"), ("cylinder", "random_5_cam"), ("box", "fast_15")]
)
def test_tracking_along_scripted_trajectories(sims, name, pattern):
    sim = sims[name]
    logs = run_trajectory(sim, PATTERNS[pattern], n_frames=30, seed=5)
    s = summarise(logs, sim.obj.diameter)
    assert logs[0].status == REGISTERED_COLD and all(g.status == TRACKED for g in logs[1:])
    assert s["kept_fraction"] == 1.0 and s["track_losses"] == 0
    assert s["t_err_median_mm"] < 5.0 and s["r_err_median_deg"] < 3.0
    assert s["add_s_ok_fraction"] == 1.0


def _frame_at(sim, T_w, rng, q=None):
    sim.set_state(T_w, q)
    f = sim.render(rng)
    return f, np.isin(f.geom_ids, sim.geom_ids)


def test_fitness_collapse_flags_a_lost_track(sims):
    sim = sims["box"]
    rng = np.random.default_rng(0)
    trk = IcpPoseTracker(sim.obj)
    assert isinstance(trk, PoseTracker)
    c = sim.view_centre()
    T_w = make_T(np.array([c[0], c[1], 0.05]), np.array([1.0, 0, 0, 0]))
    f, m = _frame_at(sim, T_w, rng)
    assert trk.track(f, m).reason == Reason.NOT_INITIALISED
    T_gt = invert(f.T_world_cam) @ T_w
    trk.init(T_gt, f.T_world_cam)
    r = trk.track(f, m)
    assert r.ok and translation_error(r.T_cam_obj, T_gt) < 0.004
    # the tracker starts from a wrong pose (box lying on its side, 4 cm off): ICP cannot recover
    T_bad = T_gt.copy()
    T_bad[:3, :3] = T_gt[:3, :3] @ quat_to_mat(rotvec_to_quat([np.pi / 2, 0, 0]))
    T_bad[:3, 3] += [0.04, 0.0, 0.0]
    trk.init(T_bad, f.T_world_cam)
    r = trk.track(f, m)
    assert not r.ok and r.reason == Reason.FITNESS_COLLAPSE and not trk.initialised
    assert "rejected_T_cam_obj" in r.extras
    # a mask without depth ends the track with a typed reason
    trk.init(T_gt, f.T_world_cam)
    f.depth[:] = np.nan
    r = trk.track(f, m)
    assert r.reason == Reason.NO_DEPTH and not trk.initialised


def test_loop_loses_the_object_out_of_view_and_reacquires_seeded(sims):
    sim = sims["box"]
    rng = np.random.default_rng(1)
    sym = object_symmetry(sim.obj)
    per = RenderedPerception(sim.obj, sim.targets())
    c = sim.view_centre()
    statuses = []
    for k in range(12):
        if 4 <= k < 7:  # the camera turns away for three frames
            q = sim.home.copy()
            q[0] += 1.2
        else:
            q = None
        T_w = make_T(
            np.array([c[0] + 0.002 * k, c[1], 0.05]), quat_to_mat(rotvec_to_quat([0, 0, 0.3 + 0.01 * k]))
        )
        f, _ = _frame_at(sim, T_w, rng, q)
        if k == 0:
            assert per.start(f, "robot, grab that box").ok
        step = per.step(f)
        statuses.append(step.status)
        if step.T_cam_obj is not None:
            T_gt = invert(f.T_world_cam) @ T_w
            assert translation_error(step.T_cam_obj, T_gt) < 0.006
            assert np.rad2deg(rotation_error(step.T_cam_obj, T_gt, sym)) < 3
            np.testing.assert_allclose(step.T_world_obj, f.T_world_cam @ step.T_cam_obj)
        else:
            assert step.reason == Reason.NOT_IN_VIEW and not step.visible
    assert statuses[0] == REGISTERED_COLD
    assert statuses[1:4] == [TRACKED] * 3
    assert statuses[4:7] == [MASK_LOST] * 3
    assert statuses[7] == REGISTERED_SEEDED
    assert statuses[8:] == [TRACKED] * 4
