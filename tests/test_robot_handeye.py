"""Hand-eye calibration: the AX = XB solve, writing the camera config, and the whole command on the sim
backend with a ChArUco board rendered in the MuJoCo scene."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from karl.config import builtin_path
from karl.geometry import invert, make_T, mat_to_quat, quat_to_rotvec, rotvec_to_quat
from karl.robot.handeye import solve_hand_eye, write_hand_eye
from karl.sim.config import HandEyeConfig, load_camera_config
from karl_cli.main import app


def _angle_deg(R):
    return float(np.rad2deg(np.linalg.norm(quat_to_rotvec(mat_to_quat(R)))))


def test_solve_recovers_an_exact_mount_from_consistent_views():
    rng = np.random.default_rng(3)
    X = make_T(np.array([0.01, 0.075, 0.03]), rotvec_to_quat(np.array([0.2, -0.1, 0.05])))
    T_base_board = make_T(np.array([0.55, 0.0, 0.0]), rotvec_to_quat(np.array([np.pi, 0.0, 0.3])))
    A, B = [], []
    for _ in range(8):
        T_base_flange = make_T(
            np.array([0.5, 0.0, 0.5]) + rng.uniform(-0.1, 0.1, 3),
            rotvec_to_quat(np.array([np.pi, 0, 0]) + rng.uniform(-0.4, 0.4, 3)),
        )
        A.append(T_base_flange)
        B.append(invert(T_base_flange @ X) @ T_base_board)
    res = solve_hand_eye(A, B, "park")
    E = invert(X) @ res.T_flange_cam
    assert np.linalg.norm(E[:3, 3]) < 1e-6 and _angle_deg(E[:3, :3]) < 1e-4
    assert res.residual_mm < 1e-3 and res.residual_deg < 1e-4


def test_result_is_written_to_the_camera_config_and_replaces_an_earlier_one(tmp_path):
    path = tmp_path / "camera.toml"
    path.write_text(builtin_path("camera").read_text())
    for dx in (0.001, 0.002):
        h = HandEyeConfig(
            (dx, 0.075, 0.025), (1.0, 0.0, 0.0, 0.0), "park", 12, 0.3, 0.04, "L515", "2026-01-01"
        )
        write_hand_eye(path, h)
    text = path.read_text()
    assert text.count("[hand_eye]") == 1 and "[depth_noise]" in text and "# Wrist RGB-D camera" in text
    load_camera_config.cache_clear()
    cfg = load_camera_config(path)
    assert cfg.hand_eye.t_flange_cam == (0.002, 0.075, 0.025) and cfg.width == load_camera_config().width
    np.testing.assert_allclose(cfg.hand_eye.T_flange_cam[:3, 3], (0.002, 0.075, 0.025))


@pytest.mark.slow
def test_calibrate_hand_eye_on_the_sim_backend_recovers_the_camera_mount(tmp_path):
    cam_cfg = tmp_path / "camera.toml"
    cam_cfg.write_text(builtin_path("camera").read_text())
    r = CliRunner().invoke(app, ["calibrate", "hand-eye", "--camera-config", str(cam_cfg), "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout)
    assert res["poses"] >= 8 and min(res["corners"]) >= 12
    assert res["sim_error_mm"] <= 2.0 and res["sim_error_deg"] <= 0.5, res  # the bar
    assert res["residual_mm"] < 2.0 and res["written"] == str(cam_cfg)
    load_camera_config.cache_clear()
    he = load_camera_config(cam_cfg).hand_eye
    assert he.camera == "sim" and he.poses == res["poses"]
    from karl.robot.handeye import sim_setup

    _, cam = sim_setup()
    truth = cam.T_flange_cam
    cam.close()
    E = invert(truth) @ he.T_flange_cam
    assert np.linalg.norm(E[:3, 3]) <= 2e-3 and _angle_deg(E[:3, :3]) <= 0.5
