"""Oracle perception (frustum, occlusion rays, calibrated noise), the calibration writer and the bench."""

import dataclasses
import json
import shutil

import numpy as np
import pytest

from karl.config.schema import builtin_path
from karl.geometry import invert, make_T, mat_to_quat, quat_to_rotvec, random_quat
from karl.objects import primitive_object
from karl.perception.calibration import error_statistics, write_oracle
from karl.perception.config import load_perception_config
from karl.perception.evaluate import FrameLog, PerceptionSim
from karl.perception.oracle import (
    OracleNoise,
    OraclePerception,
    frustum_visibility,
    occluded_keypoints,
    oracle_observe,
)

CV_DOWN = np.diag([1.0, -1.0, -1.0])  # camera looking straight down (OpenCV axes)


def _cams(n, z=0.5):
    return make_T(np.tile([0.5, 0.0, z], (n, 1)), np.tile(CV_DOWN, (n, 1, 1)))


def test_frustum_visibility_and_batched_shapes():
    rng = np.random.default_rng(0)
    n = 5
    T_obj = make_T(
        np.array([[0.5, 0, 0], [0.5, 0.2, 0], [0.5, 2.0, 0], [0.5, 0, 0.47], [0.5, 0, 0.6]]),
        random_quat(rng, n),
    )
    T_meas, vis = oracle_observe(T_obj, _cams(n), rng)
    assert T_meas.shape == (n, 4, 4) and vis.dtype == bool
    # in view; in view; far off to the side; closer than the near limit; behind the camera
    assert vis.tolist() == [True, True, False, False, False]
    p = np.array([[[0, 0, 0.5], [0, 0, 0.05], [0, 0, 3.0], [10, 0, 1]]], float)
    assert frustum_visibility(p).tolist() == [[True, False, False, False]]
    with pytest.raises(ValueError):
        oracle_observe(T_obj[0], _cams(1), rng)


def test_noise_matches_the_calibration_and_is_applied_in_the_camera_frame():
    cfg = dataclasses.replace(
        load_perception_config().oracle,
        pos_bias_cam=(0.0, 0.0, 0.002),
        pos_sigma_cam=(0.001, 0.002, 0.004),
        rot_sigma_deg=(1.0, 2.0, 3.0),
    )
    rng = np.random.default_rng(1)
    n = 20000
    T_obj = make_T(np.tile([0.5, 0.0, 0.0], (n, 1)), np.tile([1.0, 0, 0, 0], (n, 1)))
    T_cam = _cams(n)
    T_meas, vis = oracle_observe(T_obj, T_cam, rng, cfg=cfg)
    assert vis.all()
    d_cam = invert(T_cam) @ T_meas
    g_cam = invert(T_cam) @ T_obj
    dp = d_cam[:, :3, 3] - g_cam[:, :3, 3]
    np.testing.assert_allclose(dp.mean(0), [0, 0, 0.002], atol=1e-4)
    np.testing.assert_allclose(dp.std(0), cfg.pos_sigma_cam, rtol=0.05)
    dth = quat_to_rotvec(mat_to_quat(d_cam[:, :3, :3] @ np.swapaxes(g_cam[:, :3, :3], 1, 2)))
    np.testing.assert_allclose(np.rad2deg(dth.std(0)), cfg.rot_sigma_deg, rtol=0.05)
    # AR(1) noise keeps the stationary sigma and has the configured lag-1 correlation
    cfg2 = dataclasses.replace(cfg, rho=0.8)
    proc = OracleNoise(4000, np.random.default_rng(2), cfg2)
    a = proc.sample()
    b = proc.sample()
    assert np.corrcoef(a[:, 2], b[:, 2])[0, 1] == pytest.approx(0.8, abs=0.03)
    assert b[:, 2].std() == pytest.approx(0.004, rel=0.05)


def test_occlusion_rays_see_the_wall():
    box = primitive_object("box")
    sims = PerceptionSim(box), PerceptionSim(box, scene="complex")
    try:
        q = sims[0].home.copy()
        q[0] += 0.5
        T_w = make_T(np.array([0.6, 0.6, 0.05]), np.array([1.0, 0, 0, 0]))
        res = []
        for s in sims:
            s.set_state(T_w, q)
            kp = box.keypoints_obj @ T_w[:3, :3].T + T_w[:3, 3]
            occ = occluded_keypoints(s.model, [s.data], s.info.camera, kp[None], s.info.object_body)
            T_meas, vis = oracle_observe(
                T_w[None],
                s.T_world_cam()[None],
                np.random.default_rng(0),
                keypoints_obj=box.keypoints_obj,
                occluded=occ,
            )
            single = OraclePerception(s.model, s.info, np.random.default_rng(0))
            T1, v1 = single.observe(s.data)
            res.append((occ.mean(), bool(vis[0]), v1))
            assert np.linalg.norm(T1[:3, 3] - T_w[:3, 3]) < 0.05
        (occ_s, vis_s, v1_s), (occ_c, vis_c, v1_c) = res
        # (a finger pad of the gripper hides a few keypoints: the rays see the robot too)
        assert occ_s < 0.5 and vis_s and v1_s
        assert occ_c > 0.9 and not vis_c and not v1_c
    finally:
        for s in sims:
            s.close()


def _log(k, err, add_s=0.001, in_view=True):
    return FrameLog(
        k,
        in_view,
        "tracked",
        None,
        False,
        5.0,
        1.0,
        0.2,
        4.0,
        float(np.linalg.norm(err[:3])),
        0.5,
        add_s,
        list(err),
        0.9,
    )


def test_calibration_statistics_and_writer(tmp_path):
    rng = np.random.default_rng(3)
    e = np.zeros((400, 6))
    for k in range(1, 400):  # AR(1), rho = 0.6
        e[k] = 0.6 * e[k - 1] + 0.8 * rng.normal(0, [0.001, 0.002, 0.003, 0.01, 0.02, 0.03])
    logs = [_log(k, e[k] + [0, 0, 0.001, 0, 0, 0]) for k in range(400)]
    logs.append(_log(400, np.ones(6), add_s=1.0))  # a gross failure: excluded, counted
    logs.append(_log(401, np.full(6, np.nan), in_view=True))  # in view without a pose
    st = error_statistics([(logs, 0.1)])
    assert st["n_frames"] == 400
    np.testing.assert_allclose(st["pos_sigma_cam"], [0.001, 0.002, 0.003], rtol=0.2)
    np.testing.assert_allclose(st["pos_bias_cam"][2], 0.001, atol=3e-4)
    assert st["rho"] == pytest.approx(0.6, abs=0.1)
    assert st["kept_fraction"] == pytest.approx(401 / 402)
    assert st["gross_failure_fraction"] == pytest.approx(1 / 401)
    path = tmp_path / "perception.toml"
    shutil.copy(builtin_path("perception"), path)
    before = path.read_text().split("[oracle]")[0]
    st.update(objects=["box"], patterns=["linear_3"], frames=10, seed=0)
    write_oracle(st, "python -m karl.perception.calibration --test", path)
    load_perception_config.cache_clear()
    cfg = load_perception_config(path)
    assert path.read_text().split("[oracle]")[0] == before  # the rest of the file is untouched
    assert cfg.oracle.n_frames == 400 and "karl.perception.calibration --test" in cfg.oracle.source
    np.testing.assert_allclose(cfg.oracle.pos_sigma_cam, st["pos_sigma_cam"], rtol=1e-5)
    load_perception_config.cache_clear()


def test_builtin_oracle_calibration_is_measured_and_is_what_the_oracle_samples():
    o = load_perception_config().oracle
    assert "python -m karl.perception.calibration" in o.source and o.n_frames > 0
    # plausible for a wrist-camera ICP pipeline: mm-level, a few degrees, not a placeholder of zeros
    assert all(0.0002 < s < 0.02 for s in o.pos_sigma_cam), o.pos_sigma_cam
    assert all(0.05 < s < 10.0 for s in o.rot_sigma_deg), o.rot_sigma_deg
    assert 0.0 < o.kept_fraction <= 1.0 and 0.0 <= o.outlier_fraction < 0.5
    # and the oracle used by training and evaluation draws exactly these (stationary) statistics
    proc = OracleNoise(20000, np.random.default_rng(5), o)
    d = np.concatenate([proc.sample() for _ in range(3)])
    np.testing.assert_allclose(d.mean(0), 0.0, atol=0.05 * np.concatenate([o.pos_sigma_cam, o.rot_sigma_rad]).max())
    np.testing.assert_allclose(d[:, 0:3].std(0), o.pos_sigma_cam, rtol=0.05)
    np.testing.assert_allclose(np.rad2deg(d[:, 3:6].std(0)), o.rot_sigma_deg, rtol=0.05)


def test_bench_smoke():
    from karl.bench.perception import bench_perception

    r = bench_perception(
        seed=0, frames=8, objects=("box",), patterns=("linear_3",), cold_trials=1, seeded_trials=1
    )
    json.dumps(r)
    lat = r["latency_ms"]
    for k in (
        "render_depth_seg_median",
        "mask_median",
        "track_median",
        "frame_median",
        "seeded_registration_median",
        "cold_registration_median",
    ):
        assert lat[k] > 0
    # a frame is render + mask + pose of the same frame: never cheaper than its parts
    assert lat["frame_median"] >= lat["track_median"] and lat["frame_median"] >= lat["perception_share_median"]
    assert lat["frame_p95"] >= lat["frame_median"]
    acc = r["accuracy"]["linear_3"]["box"]
    assert acc["posed_frames"] <= acc["in_view_frames"] <= acc["frames"]
    assert acc["t_err_median_mm"] < 20.0, acc  # a slow box tracked by ICP: millimetres, not centimetres
    assert set(r["targets"]) >= {
        "slow_t_err_median_mm",
        "slow_kept_fraction",
        "cold_success_rate",
        "frame_ms_median",
    }
    assert r["accuracy"]["linear_3"]["box"]["frames"] == 8
