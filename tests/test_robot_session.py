"""The live loop on the sim backend: record a session, replay it to the same commands, dry runs, and the
one-line errors without the real-robot extra or without hardware."""

import io
import json
import sys
import types
import zipfile

import numpy as np
import pytest
from typer.testing import CliRunner

from karl.robot.record import STEP_FIELDS, SessionFileError, read_session
from karl.robot.replay import replay_session
from karl.robot.session import run_live
from karl_cli.main import app

pytestmark = pytest.mark.slow
runner = CliRunner()
SMALL = (160, 120)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A short recorded sim session with the shipped KARL policy."""
    path = tmp_path_factory.mktemp("session") / "s.npz"
    summary = run_live("grab the soda can", seed=1, max_time=1.5, sim_image=SMALL, record=path)
    return path, summary


def test_recorded_session_holds_frames_states_commands_and_configs(recorded):
    path, summary = recorded
    assert summary["controller"] == "policy" and summary["commands_sent"] == summary["steps"] > 10
    s = read_session(path)
    n = s.n
    assert n == summary["steps"] and s.meta["summary"]["outcome"] == summary["outcome"]
    for name, (dtype, shape, _) in STEP_FIELDS.items():
        assert s.steps[name].shape == (n, *shape) and s.steps[name].dtype == np.dtype(dtype), name
    frames = list(s.frames())
    assert len(frames) == n and frames[0].depth.shape == SMALL[::-1] and frames[0].geom_ids is not None
    assert np.all(np.diff(s.steps["t"]) > 0) and s.steps["has_pose"].sum() >= n - 1
    assert s.meta["controller"]["policy_sha256"] and s.meta["env"]["control_hz"] == summary["control_hz"]
    assert np.asarray(s.meta["camera"]["T_flange_cam"]).shape == (4, 4) and s.meta["safety"]["limit_profile"]
    # a standard tool opens it: numpy as an .npz, zipfile lists it
    names = zipfile.ZipFile(path).namelist()
    assert "session.json" in names and "steps/cmd_qd.npy" in names and "frames/depth_000000.npy" in names
    assert np.load(path)["steps/q"].shape == (n, 6)


def test_replay_reproduces_every_logged_command_exactly(recorded):
    path, _ = recorded
    r = replay_session(path)
    assert r["identical"], r
    assert r["steps"] > 10 and r["max_abs_qd_diff"] == 0.0


def test_dry_run_decides_commands_but_never_moves_the_arm(tmp_path):
    path = tmp_path / "dry.npz"
    s = run_live(
        "soda can", controller="pbvs", dry_run=True, seed=2, max_time=1.0, sim_image=SMALL, record=path
    )
    assert s["dry_run"] and s["commands_sent"] == 0 and s["steps"] == 10
    st = read_session(path).steps
    assert np.all(st["q"] == st["q"][0]) and not st["sent"].any()  # the arm stayed where it was
    assert np.abs(st["safe_qd"]).max() > 0.0  # ... though the layer passed real commands
    assert replay_session(path)["identical"]
    # a log changed by 1e-9 rad/s in one command no longer replays
    bad = tmp_path / "tampered.npz"
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(bad, "w") as dst:
        for item in src.infolist():
            data = src.read(item)
            if item.filename == "steps/cmd_qd.npy":
                a = np.load(io.BytesIO(data))
                a[5, 0] += 1e-9
                buf = io.BytesIO()
                np.save(buf, a)
                data = buf.getvalue()
            dst.writestr(item, data)
    r = replay_session(bad)
    assert not r["identical"] and r["first_mismatch_step"] == 5 and r["mismatches"]["agent_qd"] == 1
    junk = tmp_path / "junk.npz"
    junk.write_text("not a zip")
    with pytest.raises(SessionFileError, match="not a readable karl session"):
        replay_session(junk)


def test_cli_run_record_then_replay(tmp_path):
    f = tmp_path / "cli.npz"
    r = runner.invoke(
        app,
        [
            "run",
            "--backend",
            "sim",
            "--controller",
            "pbvs",
            "--max-time",
            "0.5",
            "--record",
            str(f),
            "--json",
        ],
    )
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout)
    assert summary["backend"] == "sim" and summary["record"] == str(f) and summary["steps"] == 5
    r = runner.invoke(app, ["replay", str(f), "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["identical"] is True


def _hide(monkeypatch, *modules):
    """Make ``import m`` fail for each module (as if the extra were not installed)."""
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name in modules else real(name, *a)
    )
    for m in modules:
        monkeypatch.setitem(sys.modules, m, None)


def test_without_the_extra_one_line_names_what_is_missing(monkeypatch):
    _hide(monkeypatch, "rtde_receive", "rtde_control", "pyrealsense2")
    r = runner.invoke(
        app, ["run", "--backend", "rtde", "--host", "192.0.2.1", "--camera", "realsense", "--dry-run"]
    )
    assert r.exit_code == 1
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert (
        len(lines) == 1 and "ur_rtde" in lines[0] and "pyrealsense2" in lines[0] and "karl[real]" in lines[0]
    )
    assert "Traceback" not in r.output
    r = runner.invoke(app, ["run", "--backend", "rtde", "--dry-run"])
    assert r.exit_code == 1 and "--host" in r.output


def _fake_ur_rtde(monkeypatch, reachable: bool):
    class Receive:
        def __init__(self, host):
            if not reachable:
                raise RuntimeError(f"timeout connecting to {host}:30004")

        def getActualQ(self):
            from karl.sim.config import load_robot_config

            return list(load_robot_config().arm.home)

        def getActualQd(self):
            return [0.0] * 6

        def isConnected(self):
            return True

        def disconnect(self):
            pass

    class Control:
        def __init__(self, *a):
            raise AssertionError("a dry run must never open the control interface")

    import importlib.machinery

    for name, attrs in (
        ("rtde_receive", {"RTDEReceiveInterface": Receive}),
        ("rtde_control", {"RTDEControlInterface": Control}),
    ):
        mod = types.ModuleType(name)
        mod.__dict__.update(attrs)
        mod.__spec__ = importlib.machinery.ModuleSpec(name, None)
        monkeypatch.setitem(sys.modules, name, mod)


def _fake_pyrealsense2(monkeypatch):
    import importlib.machinery

    mod = types.ModuleType("pyrealsense2")
    mod.context = lambda: types.SimpleNamespace(query_devices=lambda: [])
    mod.__spec__ = importlib.machinery.ModuleSpec("pyrealsense2", None)
    monkeypatch.setitem(sys.modules, "pyrealsense2", mod)


def test_without_hardware_one_line_says_what_is_not_there(monkeypatch, tmp_path):
    _fake_pyrealsense2(monkeypatch)
    _fake_ur_rtde(monkeypatch, reachable=False)
    r = runner.invoke(app, ["run", "--backend", "rtde", "--host", "192.0.2.1", "--dry-run"])
    assert r.exit_code == 1 and "cannot reach the UR controller at 192.0.2.1" in r.output, r.output
    assert len([ln for ln in r.output.splitlines() if ln.strip()]) == 1
    _fake_ur_rtde(monkeypatch, reachable=True)  # the arm answers (read-only), the camera is not plugged in
    cam = tmp_path / "camera.toml"
    from karl.config import builtin_path

    cam.write_text(
        builtin_path("camera").read_text() + "\n[hand_eye]\nt_flange_cam = [0.0, 0.08, 0.03]\n"
        'q_flange_cam = [1.0, 0.0, 0.0, 0.0]\nmethod = "park"\nposes = 12\nresidual_mm = 0.5\n'
        'residual_deg = 0.05\ncamera = "L515"\n'
    )
    r = runner.invoke(
        app, ["run", "--backend", "rtde", "--host", "127.0.0.1", "--dry-run", "--camera-config", str(cam)]
    )
    assert r.exit_code == 1 and "no RealSense camera found" in r.output, r.output
    assert len([ln for ln in r.output.splitlines() if ln.strip() and "WARNING" not in ln]) == 1


def test_live_agent_looks_for_a_lost_object_instead_of_closing(recorded):
    """A live session runs the look-at servo as KARL is evaluated: once the pose has been lost for longer
    than the tracker's bridge, the agent's joint command is the servo's (not the policy's) and a close
    action starts no closure; with a fresh pose the policy's command passes through."""
    from karl.estimation.recovery import look_at_joint_velocities
    from karl.robot.session import build_agent

    path, _ = recorded
    s = read_session(path)
    assert s.meta["env"]["lost_control"] == "look_at"
    agent = build_agent(s.meta)
    st = s.steps
    for k, frame in enumerate(s.frames()):
        agent.step(float(st["t"][k]), st["q"][k], st["qd"][k], float(st["gripper_width"][k]), frame)
        if k == 3:
            break
    assert agent.registered and agent.phase == "open"
    T_tcp = agent._frames[1][0]
    a = np.zeros(7)
    a[:6], a[6] = 0.5, 1.0
    qd, _ = agent._grasp_event(a, T_tcp, 0.085, 0.05)  # a fresh pose: the policy's speeds, the closure starts
    np.testing.assert_allclose(qd, a[:6] * agent.cmd_scale)
    assert agent.phase == "closing" and agent.closures == 1
    agent._enter("open", 0)
    agent.lost_time[:] = agent.cfg.tracker_bridge_s + 0.05
    qd, _ = agent._grasp_event(a, T_tcp, 0.085, 0.05)
    want = look_at_joint_velocities(agent.q, agent.T_tool0_tcp, agent._frames[2], agent._frames[1][:, :3, 3],
                                    agent.ekf.p, agent.ekf.v, agent.ekf.pos_sigma3, agent.cfg.look_at_gains())[0]
    np.testing.assert_allclose(qd, want)
    assert np.linalg.norm(qd - a[:6] * agent.cmd_scale) > 0.1
    assert agent.phase == "open" and agent.closures == 1
