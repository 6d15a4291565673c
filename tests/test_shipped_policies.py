"""The shipped policies load as plain weights and still solve the task (small batches)."""

import pytest

from karl.assets import policy_path
from karl.control.policy import KarlPolicy
from karl.eval.stage_eval import evaluate_stage

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("curriculum", ["karl", "earl", "karl_no_ekf", "earl_ekf"])
def test_shipped_policy_files_load(curriculum):
    pol = KarlPolicy.load(policy_path(curriculum))
    assert pol.meta["curriculum"] == curriculum


def test_karl_policy_on_the_real_task_matches_its_measured_baseline():
    """The first milestone's policy judged on the real task (cell-safe limits, physics judge): 47.5 % at 1000
    episodes (docs/eval/real-task.md); a 64-episode sample stays well inside a regression band."""
    res = evaluate_stage(5, curriculum="karl", episodes=64, n_envs=64, seed=123, judge="physics")
    assert res["judge"] == "physics" and res["conditions"]["limit_profile"] == "cell_safe"
    assert 25.0 <= res["success_pct"] <= 75.0, res
    assert res["peak_tcp_speed_m_s"]["max"] <= 0.25 * 1.02
    assert res["median_time_to_grasp_s"] > 0.57 + 0.2 + 0.4 + 1.0  # closing + settle + lift + hold at least


def test_earl_loses_the_object_for_good_where_karl_re_registers():
    """KARL's final distribution has 30 % forced blackouts: EARL (no re-registration) ends many episodes as
    tracking failures, KARL (seeded re-registration) few."""
    karl = evaluate_stage(5, curriculum="karl", episodes=64, n_envs=64, seed=7, judge="kinematic")
    earl = evaluate_stage(5, curriculum="karl", policy=policy_path("earl"), episodes=64, n_envs=64, seed=7,
                          judge="kinematic")
    assert earl["tracking_failure_pct"] >= karl["tracking_failure_pct"] + 10.0, (karl, earl)
    assert earl["premature_grasp_pct"] > karl["premature_grasp_pct"]
