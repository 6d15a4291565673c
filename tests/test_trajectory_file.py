"""Trajectory files: any CSV with the columns, interpolation at the control rate, one-line errors,
and the commands that run them (`karl eval trajectories`, `karl run --trajectory`)."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from karl.sim.trajectory_file import TrajectoryFileError, check_clearance, load_trajectory, slerp
from karl_cli.main import app


def _write(path, header, rows, sep=","):
    path.write_text(sep.join(header) + "\n" + "\n".join(sep.join(str(v) for v in r) for r in rows) + "\n")
    return path


def _line(t0=0.0, t1=6.0, n=13, y0=-0.15, y1=0.15, yaw1=np.pi / 2, z=0.06):
    """Samples (t, x, y, z, qw, qx, qy, qz) of a straight pass across the table with a yaw turn."""
    t = np.linspace(t0, t1, n)
    a = (t - t0) / (t1 - t0)
    yaw = a * yaw1
    return [[ti, 0.55, y0 + ai * (y1 - y0), z, np.cos(w / 2), 0.0, 0.0, np.sin(w / 2)] for ti, ai, w in zip(t, a, yaw)]


COLS = ["t", "x", "y", "z", "qw", "qx", "qy", "qz"]


def test_any_column_order_extra_columns_and_delimiters(tmp_path):
    rows = _line(t0=2.0)
    order = [7, 0, 3, 1, 6, 2, 5, 4]  # qz, t, z, x, qy, y, qx, qw
    other = _write(tmp_path / "other.csv", ["frame"] + [COLS[i].upper() for i in order] + ["note"],
                   [[k] + [r[i] for i in order] + ["ok"] for k, r in enumerate(rows)], sep=";")
    plain = _write(tmp_path / "plain.csv", COLS, rows)
    a, b = load_trajectory(other), load_trajectory(plain)
    assert np.allclose(a.p_world_obj, b.p_world_obj) and np.allclose(a.q_world_obj, b.q_world_obj)
    assert a.t_start == 2.0 and a.t[0] == 0.0 and a.duration == pytest.approx(4.0)


def test_linear_position_and_slerp_orientation_between_samples(tmp_path):
    traj = load_trajectory(_write(tmp_path / "a.csv", COLS, _line(n=2)))
    p, q = traj.pose(np.array([0.0, 1.5, 3.0, 6.0, 9.0]))
    assert np.allclose(p[:, 1], [-0.15, -0.075, 0.0, 0.15, 0.15])  # held at the last sample after the end
    yaw = 2 * np.arctan2(q[:, 3], q[:, 0])
    assert np.allclose(yaw, [0, np.pi / 8, np.pi / 4, np.pi / 2, np.pi / 2])  # constant rate: slerp
    q0, q1 = np.array([[1.0, 0, 0, 0]]), np.array([[-np.cos(0.2), 0, 0, -np.sin(0.2)]])  # same rotation, other sign
    assert np.allclose(np.abs(slerp(q0, q1, np.array([0.5]))), [[np.cos(0.1), 0, 0, np.sin(0.1)]])


@pytest.mark.parametrize("edit,needle", [
    (lambda r: r.__setitem__(5, [r[4][0]] + r[5][1:]), "line 7: time .* does not come after"),
    (lambda r: r[3].__setitem__(2, "nan"), "line 5: column 'y' is not finite"),
    (lambda r: r[3].__setitem__(2, "abc"), "line 5: column 'y' is not a number"),
    (lambda r: r[2].__setitem__(4, 0.8), "line 4: quaternion .* length 0.8"),
    (lambda r: r[6].__setitem__(1, 1.2), "line 8: position .* out of the UR5e's reach"),
    (lambda r: r[6].__setitem__(3, -0.05), "line 8: position .* below the table"),
    (lambda r: [x.__setitem__(1, 0.05) for x in r], "line 2: position .* 0.1.. m from the robot base's axis"),
    (lambda r: r.__delitem__(slice(1, None)), "1 sample"),
])
def test_bad_files_fail_in_one_line_naming_the_line(tmp_path, edit, needle):
    rows = [list(r) for r in _line()]
    edit(rows)
    with pytest.raises(TrajectoryFileError, match=needle) as e:
        load_trajectory(_write(tmp_path / "bad.csv", COLS, rows))
    assert "\n" not in str(e.value) and "bad.csv" in str(e.value)


def test_missing_columns_and_files(tmp_path):
    with pytest.raises(TrajectoryFileError, match="missing column.*qw, qx"):
        load_trajectory(_write(tmp_path / "a.csv", ["t", "x", "y", "z", "qy", "qz"], [[0, 0.5, 0, 0.1, 0, 0]] * 3))
    with pytest.raises(TrajectoryFileError, match="not found"):
        load_trajectory(tmp_path / "nope.csv")
    with pytest.raises(TrajectoryFileError, match="lines 2–3: the path between them passes 0.000 m from"):
        load_trajectory(_write(tmp_path / "b.csv", COLS, [[0, 0.4, -0.4, 0.1, 1, 0, 0, 0], [1, -0.4, 0.4, 0.1, 1, 0, 0, 0]]))


def test_objects_may_not_sink_into_the_table(tmp_path):
    traj = load_trajectory(_write(tmp_path / "low.csv", COLS, _line(z=0.02)))
    check_clearance(traj, 0.02, "soda can")
    with pytest.raises(TrajectoryFileError, match="below the coffee cup's resting height"):
        check_clearance(traj, 0.05, "coffee cup")


def test_the_env_follows_the_file_at_its_control_rate(tmp_path):
    from karl.task.config import load_env_config
    from karl.task.env import BatchedEnv

    path = _write(tmp_path / "a.csv", COLS, _line(t0=1.0, n=5))
    traj = load_trajectory(path)
    for hz in (10.0, 20.0):
        env = BatchedEnv(2, load_env_config().replace(trajectory=str(path), control_hz=hz, object_start="near"), seed=3)
        try:
            p0 = env.motion.p_world_obj.copy()
            assert np.allclose(p0, traj.p_world_obj[0])  # starts where the file does, not near the camera
            steps = int(hz * 2)
            for _ in range(steps):
                env.step(np.zeros((2, 7)))
            p, q = traj.pose(np.array([2.0]))
            assert np.allclose(env.motion.p_world_obj, p, atol=1e-9) and np.allclose(env.motion.q_world_obj, q, atol=1e-9)
            assert np.allclose(env.motion.v_world[:, 1], 0.06, atol=1e-6)  # 0.3 m in 5 s
        finally:
            env.close()
    with pytest.raises(TrajectoryFileError, match="not found"):
        load_env_config().replace(trajectory=str(tmp_path / "missing.csv"))


def test_eval_trajectories_rejects_a_bad_folder_in_one_line(tmp_path):
    runner = CliRunner()
    r = runner.invoke(app, ["eval", "trajectories", str(tmp_path / "none")])
    assert r.exit_code == 1 and "not found" in r.output
    r = runner.invoke(app, ["eval", "trajectories", str(tmp_path)])
    assert r.exit_code == 1 and "no trajectory files" in r.output
    rows = [list(r) for r in _line()]
    rows[3][5] = 0.5
    _write(tmp_path / "b.csv", COLS, rows)
    r = runner.invoke(app, ["eval", "trajectories", str(tmp_path)])
    assert r.exit_code == 1 and "b.csv line 5: quaternion" in r.output and len(r.output.strip().splitlines()) == 1


@pytest.mark.slow
def test_eval_trajectories_reports_per_file_and_overall(tmp_path):
    _write(tmp_path / "cross.csv", COLS, _line(n=7))
    _write(tmp_path / "still.csv", COLS, [[t, 0.55, 0.0, 0.06, 1, 0, 0, 0] for t in (0.0, 1.0)])
    r = CliRunner().invoke(app, ["eval", "trajectories", str(tmp_path), "--object", "soda can", "--stage", "0", "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout)
    assert [e["file"] for e in res["episodes"]] == ["cross.csv", "still.csv"] and res["judge"] == "physics"
    assert set(res["per_file"]) == {"cross.csv", "still.csv"} and res["overall"]["episodes"] == 2
    for e in res["episodes"]:
        assert e["outcome"] in ("success", "timeout", "collision", "tracking_failure", "grasp_failure")
        assert (e["time_to_grasp_s"] is None) == (e["outcome"] != "success")
    total = sum(res["overall"][f"{k}_pct"] for k in ("success", "timeout", "collision", "tracking_failure",
                                                     "grasp_failure"))
    assert total == pytest.approx(100.0)


@pytest.mark.slow
def test_run_shows_one_trajectory(tmp_path):
    from karl.pipeline.run import run_episode

    path = _write(tmp_path / "cross.csv", COLS, _line(n=7))
    s = run_episode("soda can", perception="oracle", controller="pbvs", trajectory=path, video=False, max_time=2.0,
                    judge="kinematic", out=tmp_path / "out")
    assert s["motion"] == "trajectory:cross.csv" and s["episode_time_s"] <= 2.0
    trace = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert trace["motion"] == "trajectory:cross.csv"
