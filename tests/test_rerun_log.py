"""`karl run --rerun`: the episode's Rerun recording holds the scene, camera, poses, EKF, grasp and events."""

from __future__ import annotations

import importlib
import os
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from karl_cli.main import app

runner = CliRunner()


def _extra(module: str):
    """The optional extra's module; skipped where it is not installed, except in CI, which installs it."""
    return importlib.import_module(module) if os.environ.get("CI") else pytest.importorskip(module)


def _read(path):
    """{entity path: {column: values concatenated over the chunks (rows on the ``step`` timeline)}}."""
    rr = _extra("rerun")
    store = rr.chunk.RrdReader(path).stream().collect()
    out: dict[str, dict[str, list]] = {}
    for chunk in store.stream():
        batch = chunk.to_record_batch()
        cols = out.setdefault(chunk.entity_path, {})
        for name in batch.schema.names:
            if name in ("rerun.controls.RowId", "log_time", "sim_time"):
                continue
            cols.setdefault(name, []).extend(batch.column(name).to_pylist())
    return out


@pytest.mark.slow
def test_recording_holds_the_episode(tmp_path):
    _extra("rerun")
    from karl.pipeline.run import run_episode

    rrd = tmp_path / "rec" / "episode.rrd"
    s = run_episode("cylinder", perception="oracle", controller="pbvs", video=False, max_time=10.0,
                    judge="kinematic", seed=1, rerun=rrd)
    assert s["rerun"] == str(rrd) and rrd.stat().st_size > 0
    n_frames = round(s["episode_time_s"] * s["control_hz"]) + 1  # step 0 = the initial registration
    data = _read(rrd)
    # the scene's bodies: a pose per frame, meshes once
    for body in ("shoulder_link", "wrist_3_link", "gripper_base", "finger_0", "object"):
        assert data[f"/world/scene/{body}"]["step"] == list(range(n_frames)), body
        assert any(p.startswith(f"/world/scene/{body}/") and "Mesh3D:vertex_positions" in c for p, c in data.items())
    # wrist camera colour, depth (mm) and mask on every frame, under the camera's pinhole
    assert "Pinhole:image_from_camera" in data["/world/camera/image"]
    for img in ("rgb", "depth", "mask"):
        assert sorted(data[f"/world/camera/image/{img}"]["step"]) == list(range(n_frames)), img
    assert data["/world/camera/image/depth"]["DepthImage:meter"][0] == [1000.0]
    # true, estimated and EKF poses; the 3σ ellipsoid; the grasp and the TCP
    for path in ("/world/object/true", "/world/object/estimate", "/world/object/ekf", "/world/grasp", "/world/tcp"):
        assert len(data[path]["Transform3D:translation"]) == n_frames, path
    half = np.array([h[0] for h in data["/world/ekf/position_3sigma"]["Ellipsoids3D:half_sizes"]])
    assert half.shape == (n_frames, 3) and np.all(half > 0) and np.all(half < 0.5)
    # gripper state and closure events
    closed = [v[0] for v in data["/plots/gripper_closed"]["Scalars:scalars"]]
    assert len(closed) == n_frames and closed[0] == 0.0
    events = [t[0] for t in data["/events"]["TextLog:text"]]
    assert s["outcome"] == "success", s  # PBVS grasps this episode (seed 1) within 10 s
    assert any(e.startswith("closure 1 started") for e in events), events
    assert any(e.startswith("grasp held") for e in events), events
    assert events[-1].startswith("outcome success")
    assert max(closed) == 1.0


@pytest.mark.slow
def test_rendered_perception_adds_the_pipelines_mask(tmp_path):
    _extra("rerun")
    from karl.pipeline.run import run_episode

    rrd = tmp_path / "rendered.rrd"
    s = run_episode("cylinder", perception="rendered", controller="pbvs", video=False, max_time=0.3,
                    judge="kinematic", seed=1, rerun=rrd)
    n_frames = round(s["episode_time_s"] * s["control_hz"]) + 1
    masks = _read(rrd)["/world/camera/image/pipeline_mask"]
    assert sorted(masks["step"]) == list(range(n_frames))
    assert all(b is not None for b in masks["SegmentationImage:buffer"])


def test_position_ellipsoid_is_three_sigma_along_the_eigenvectors():
    from karl.geometry.rotations import quat_to_mat
    from karl.pipeline.rerun_log import position_ellipsoid

    R = quat_to_mat(np.array([0.9, 0.1, -0.3, 0.2]) / np.linalg.norm([0.9, 0.1, -0.3, 0.2]))
    sig = np.array([0.01, 0.02, 0.05])  # m
    P = R @ np.diag(sig**2) @ R.T
    half, q = position_ellipsoid(P)
    V = quat_to_mat(q)
    assert np.allclose(V @ np.diag((half / 3.0) ** 2) @ V.T, P, atol=1e-12)
    assert np.allclose(np.sort(half), 3.0 * sig)


def test_rerun_without_the_extra_is_one_line(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun → ImportError
    r = runner.invoke(app, ["run", "--perception", "oracle", "--no-video", "--rerun", str(tmp_path / "e.rrd")])
    assert r.exit_code == 1
    assert 'pip install "karl[rerun]"' in r.output and "Traceback" not in r.output


def test_rerun_needs_an_rrd_file_name(tmp_path):
    _extra("rerun")
    r = runner.invoke(app, ["run", "--perception", "oracle", "--no-video", "--rerun", str(tmp_path / "episode.txt")])
    assert r.exit_code == 1 and "ending in .rrd" in r.output and "Traceback" not in r.output
