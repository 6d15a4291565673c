"""The shipped policies load as plain weights and still solve the task (small batches)."""

import pytest

from karl.assets import policy_path
from karl.control.policy import KarlPolicy
from karl.eval.stage_eval import evaluate_stage

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("curriculum", ["karl", "earl", "karl_no_ekf", "earl_ekf"])
def test_shipped_policy_files_load(curriculum):
    from karl.control.policy import read_policy_file
    from karl.control.provenance import weights_checksum

    pol = KarlPolicy.load(policy_path(curriculum))
    assert pol.meta["curriculum"] == curriculum
    data = read_policy_file(policy_path(curriculum))  # checked against their stored weights checksum
    assert data["weights_sha256"] == weights_checksum(data)
    assert data["meta"]["provenance"]["obs_layout"] == pol.obs_layout


def test_the_physics_judge_holds_nothing_for_a_policy_that_closes_on_air(tmp_path):
    """The negative control of the band test below: the KARL network with its action head replaced by
    "arm still, gripper closed" closes again and again away from the object; a judge that always said
    "held" would score it, the physics judge must not."""
    import torch

    from karl.control.policy import save_policy_file

    data = torch.load(policy_path("karl"), weights_only=True)
    state = dict(data["policy_state"])
    state["action_net.weight"] = torch.zeros_like(state["action_net.weight"])
    state["action_net.bias"] = torch.tensor([0.0] * 6 + [5.0])  # joints 0, gripper closed
    save_policy_file(tmp_path / "close.pt", {**{k: v for k, v in data.items() if k not in ("format", "weights_sha256")},
                                             "policy_state": state})
    res = evaluate_stage(5, curriculum="karl", policy=tmp_path / "close.pt", episodes=4, n_envs=4, seed=123,
                         judge="physics", objects="cylinder")
    assert res["closures_per_episode"] >= 1.0  # closures did happen and were judged
    assert res["success_pct"] == 0.0, res


def test_karl_policy_on_the_real_task_matches_its_measured_evaluation():
    """The shipped KARL policy (trained on the real task) on its final stage's distribution over the built-in
    objects, physics-judged: 88 % [80, 93] over 100 episodes (docs/eval/report/objects.json).  A 60-episode
    sample stays above a floor that a policy failing in a third of its episodes would miss."""
    res = evaluate_stage(5, curriculum="karl", episodes=60, n_envs=60, seed=123, judge="physics", objects="builtin")
    assert res["judge"] == "physics" and res["conditions"]["limit_profile"] == "cell_safe"
    assert res["conditions"]["objects"] == ["coffee cup", "milk carton", "soda can", "bottle", "cereal box", "toy duck"]
    assert res["success_pct"] >= 70.0, res
    assert res["peak_tcp_speed_m_s"]["max"] <= 0.25 * 1.02
    assert res["median_time_to_grasp_s"] > 0.57 + 0.2 + 0.4 + 1.0  # closing + settle + lift + hold at least


def test_earl_loses_the_object_for_good_where_karl_re_registers():
    """KARL's final distribution has 30 % forced blackouts during the approach and disruptive spikes: EARL (no
    re-registration) ends many more episodes as tracking failures than KARL (seeded re-registration)."""
    karl = evaluate_stage(5, curriculum="karl", episodes=120, n_envs=60, seed=7, judge="kinematic", objects="builtin")
    earl = evaluate_stage(5, curriculum="karl", policy=policy_path("earl"), episodes=120, n_envs=60, seed=7,
                          judge="kinematic", objects="builtin")
    assert earl["tracking_failure_pct"] >= karl["tracking_failure_pct"] + 5.0, (karl, earl)
