"""Model clouds, pose metrics, and registration (cold, seeded, bad input)."""

import dataclasses

import numpy as np
import pytest
import trimesh

from karl.geometry import invert, make_T, quat_to_mat, random_quat, rotvec_to_quat
from karl.objects import primitive_object
from karl.objects.spec import GeomPart
from karl.perception.camera import RgbdFrame
from karl.perception.config import MAX_SEEDED_HYPOTHESES, load_perception_config
from karl.perception.evaluate import PerceptionSim, registration_trials, summarise_trials
from karl.perception.metrics import (
    add_s,
    object_symmetry,
    rotation_error,
    rotation_error_vector,
    translation_error,
)
from karl.perception.model_points import model_cloud, sample_surface
from karl.perception.protocols import PoseRegistrar, Reason
from karl.perception.registration import IcpRegistrar

# ------------------------------------------------------------------ model points


@pytest.mark.parametrize("name", ["box", "cylinder", "sphere"])
def test_primitive_surface_samples_lie_on_the_surface(name):
    spec = primitive_object(name)
    P, N = sample_surface(spec, 3000, np.random.default_rng(0))
    assert P.shape == N.shape == (3000, 3)
    np.testing.assert_allclose(np.linalg.norm(N, axis=1), 1.0, atol=1e-9)
    if name == "box":
        h = np.asarray(spec.extent)
        d = np.min(h - np.abs(P), axis=1)  # distance to the nearest face
        assert np.all(np.abs(d) < 1e-9)
    elif name == "cylinder":
        r, hl = spec.parts[0].size
        on_side = np.isclose(np.hypot(P[:, 0], P[:, 1]), r)
        on_cap = np.isclose(np.abs(P[:, 2]), hl)
        assert np.all(on_side | on_cap)
    else:
        np.testing.assert_allclose(np.linalg.norm(P, axis=1), spec.parts[0].size[0])
    # outward normals
    assert np.all(np.sum(P * N, axis=1) > 0)


def test_mesh_parts_and_interior_points_removed(tmp_path):
    trimesh.creation.box((0.06, 0.06, 0.1)).export(tmp_path / "b.obj")
    spec = dataclasses.replace(
        primitive_object("box"),
        name="mesh-and-rod",
        parts=(GeomPart("mesh", mesh_file=tmp_path / "b.obj"), GeomPart("box", (0.01, 0.01, 0.08))),
    )
    P, _ = sample_surface(spec, 2000, np.random.default_rng(0))
    inside_box = np.all(np.abs(P) < np.array([0.03, 0.03, 0.05]) - 2e-4, axis=1)
    assert not inside_box.any()  # the rod's surface inside the box is not visible
    assert (np.abs(P[:, 2]) > 0.05 + 1e-6).sum() > 20  # its protruding ends are
    c = model_cloud(spec, 500)
    assert c.points.shape == (500, 3) and c.diameter == pytest.approx(
        np.linalg.norm([0.06, 0.06, 0.16]), rel=0.05
    )


# ------------------------------------------------------------------ metrics


def test_symmetry_aware_errors_and_add_s():
    rng = np.random.default_rng(1)
    box, cyl, sph = (primitive_object(n) for n in ("box", "cylinder", "sphere"))
    sb, sc, ss = object_symmetry(box), object_symmetry(cyl), object_symmetry(sph)
    assert len(sb.discrete) == 8  # square cross-section box: D4
    assert sc.kind == "z" and ss.kind == "full"
    T = make_T(rng.normal(size=3), random_quat(rng))
    for R_sym, sym in [
        (quat_to_mat(rotvec_to_quat([0, 0, np.pi / 2])), sb),
        (quat_to_mat(rotvec_to_quat([0, 0, 1.234])), sc),
        (quat_to_mat(rotvec_to_quat([np.pi, 0, 0])), sc),
        (quat_to_mat(random_quat(rng)), ss),
    ]:
        T2 = T.copy()
        T2[:3, :3] = T[:3, :3] @ R_sym
        assert rotation_error(T2, T, sym) == pytest.approx(0.0, abs=1e-6)
    # a small true error is measured exactly, and the error vector agrees with the angle
    dR = quat_to_mat(rotvec_to_quat([0.05, -0.02, 0.03]))
    T3 = T.copy()
    T3[:3, :3] = dR @ T[:3, :3]
    T3[:3, 3] += [0.003, 0, -0.004]
    assert rotation_error(T3, T) == pytest.approx(np.linalg.norm([0.05, -0.02, 0.03]))
    np.testing.assert_allclose(rotation_error_vector(T3, T, sb), [0.05, -0.02, 0.03], atol=1e-9)
    assert translation_error(T3, T) == pytest.approx(0.005)
    cloud = model_cloud(box)
    assert add_s(T, T, cloud) == 0.0
    assert 0.002 < add_s(T3, T, cloud) <= 0.005 + 1e-9  # closest-point distance ≤ the 5 mm shift


# ------------------------------------------------------------------ registration


@pytest.fixture(scope="module")
def box_sim():
    s = PerceptionSim(primitive_object("box"))
    yield s
    s.close()


def test_cold_and_seeded_registration_succeed(box_sim):
    cfg = load_perception_config()
    cold = summarise_trials(registration_trials(box_sim, 4, seed=3, seeded=False, cfg=cfg))
    seeded = summarise_trials(registration_trials(box_sim, 4, seed=4, seeded=True, cfg=cfg))
    assert cold["success_rate"] == 1.0 and seeded["success_rate"] == 1.0
    assert seeded["n_hypotheses"] <= MAX_SEEDED_HYPOTHESES
    assert cold["n_hypotheses"] > seeded["n_hypotheses"]
    assert cold["t_err_median_mm"] < 5 and cold["r_err_median_deg"] < 3


def test_bad_input_gives_typed_results(box_sim):
    reg = IcpRegistrar(box_sim.obj)
    assert isinstance(reg, PoseRegistrar)
    c = box_sim.view_centre()
    T_w = make_T(np.array([c[0], c[1], 0.05]), np.array([1.0, 0, 0, 0]))
    box_sim.set_state(T_w)
    f = box_sim.render(np.random.default_rng(0))
    mask = np.isin(f.geom_ids, box_sim.geom_ids)
    prior = invert(f.T_world_cam) @ T_w
    K, shape = f.K, f.depth.shape
    cases = {
        Reason.NO_DEPTH: (RgbdFrame(np.zeros(shape, np.float32), K), mask),
        Reason.NO_DEPTH + " (nan)": (RgbdFrame(np.full(shape, np.nan, np.float32), K), mask),
        Reason.NOT_IN_VIEW: (f, np.zeros(shape, bool)),
        Reason.NOT_IN_VIEW + " (none)": (f, None),
        Reason.TOO_FEW_POINTS: (f, mask & (np.cumsum(mask.ravel()).reshape(shape) <= 5)),
    }
    depth_hole = f.depth.copy()
    depth_hole[mask] = 0.0
    cases[Reason.DEPTH_OUT_OF_RANGE] = (RgbdFrame(depth_hole, K, T_world_cam=f.T_world_cam), mask)
    for key, (frame, m) in cases.items():
        for p in (None, prior):
            r = reg.register(frame, m, p)
            assert r.T_cam_obj is None and not r.ok and r.reason == key.split(" ")[0], key
    # a mask on the wrong pixels (the table) is rejected by the consistency score, not an exception
    wrong = np.roll(mask, 60, axis=1) & ~mask
    r = reg.register(f, wrong)
    assert r.reason in (Reason.LOW_SCORE, None)
    with pytest.raises(ValueError):
        reg.register(f, mask, np.full((4, 4), np.nan))
