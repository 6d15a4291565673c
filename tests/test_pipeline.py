"""`karl run`'s pipeline with rendered perception, the shipped policy and physics closures."""

import json

import pytest

from karl.pipeline.run import run_episode

pytestmark = pytest.mark.slow


def test_rendered_pipeline_grasps_a_moving_can_and_writes_video(tmp_path):
    s = run_episode("robot, grab that soda can", seed=2, out=tmp_path, video=True)
    assert s["outcome"] == "success", s
    assert s["perception"] == "rendered" and s["controller"] == "policy"
    assert s["perception_status"]["registered_cold"] >= 1 and s["perception_status"].get("tracked", 0) > 10
    assert s["time_to_grasp_s"] < 10.0
    assert (tmp_path / "rollout.mp4").stat().st_size > 10_000
    saved = json.loads((tmp_path / "summary.json").read_text())
    assert saved["outcome"] == "success" and len(saved["trace"]) > 10


def test_unknown_request_lists_candidates():
    from karl.perception.language import UnknownTargetError

    with pytest.raises(UnknownTargetError, match="coffee cup"):
        run_episode("grab the teapot", video=False)
