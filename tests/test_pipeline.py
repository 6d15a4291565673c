"""`karl run`'s pipeline: rendered perception, cell-safe arm limits and grasps judged in physics."""

import json

import pytest

from karl.pipeline.run import run_episode

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("request_, seed", [("robot, grab that cereal box", 1), ("grab the coffee cup", 1)])
def test_rendered_pipeline_grasps_a_moving_object_in_physics_and_writes_video(tmp_path, request_, seed):
    s = run_episode(request_, controller="pbvs", seed=seed, out=tmp_path, video=True)
    assert s["outcome"] == "success", s
    assert s["perception"] == "rendered" and s["judge"] == "physics" and s["limit_profile"] == "cell_safe"
    assert s["perception_status"]["registered_cold"] >= 1 and s["perception_status"].get("tracked", 0) > 10
    # at ≤ 0.25 m/s the approach takes seconds, and the grasp itself ≥ closing + settle + lift + hold
    assert 2.5 < s["time_to_grasp_s"] < 20.0
    assert s["peak_tcp_speed_m_s"] <= 0.25 * 1.02
    assert (tmp_path / "rollout.mp4").stat().st_size > 10_000
    saved = json.loads((tmp_path / "summary.json").read_text())
    assert saved["outcome"] == "success" and len(saved["trace"]) > 10


def test_shipped_policy_runs_the_rendered_pipeline(tmp_path):
    s = run_episode("soda can", seed=2, out=tmp_path, video=False, max_time=4.0)
    assert s["controller"] == "policy" and s["outcome"] in ("success", "timeout", "collision", "tracking_failure")
    assert s["peak_tcp_speed_m_s"] <= 0.25 * 1.02 and s["episode_time_s"] <= 4.0
    assert s["lost_control"] == "look_at" and 0.0 <= s["look_at_s"] <= s["episode_time_s"]


def test_bad_lost_control_is_one_line_before_any_work():
    from karl.errors import UnknownNameError

    with pytest.raises(UnknownNameError, match="look_at"):
        run_episode("soda can", lost_control="search", video=False)


def test_unknown_request_lists_candidates():
    from karl.perception.language import UnknownTargetError

    with pytest.raises(UnknownTargetError, match="coffee cup"):
        run_episode("grab the teapot", video=False)
