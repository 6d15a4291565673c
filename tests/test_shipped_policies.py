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


def test_karl_policy_succeeds_on_the_final_stage_with_physics_checks():
    res = evaluate_stage(5, curriculum="karl", episodes=64, n_envs=64, seed=123, judge="physics")
    assert res["success_pct"] >= 85.0, res  # 1000-episode figure in assets/policies/README.md
    assert res["collision_pct"] <= 5.0


def test_karl_beats_earl_on_karls_final_distribution():
    karl = evaluate_stage(5, curriculum="karl", episodes=64, n_envs=64, seed=7)
    earl = evaluate_stage(5, curriculum="karl", policy=policy_path("earl"), episodes=64, n_envs=64, seed=7)
    assert karl["success_pct"] > earl["success_pct"], (karl, earl)
