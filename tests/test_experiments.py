"""The paper's experiments as data (`config/experiments.toml`) and their tables."""

import pytest

from karl.errors import ConfigError, UnknownNameError
from karl.eval.experiments import get_experiment, load_experiments, run_experiment

pytestmark = pytest.mark.slow


def test_every_experiment_loads_with_valid_cells_and_paper_columns():
    exps = load_experiments()
    assert list(exps) == ["speed", "time-limit", "workspace", "tracking-loss", "ablation", "objects"]
    assert [m.policy for m in exps["speed"].methods] == ["earl", "karl", "pbvs"]  # PBVS is the third method of A-D
    assert [r.objects for r in exps["objects"].rows] == ["builtin", "heldout"]
    assert exps["speed"].paper_other["collision"]["karl"][4] == 18.58  # the paper's other outcome columns
    assert len(exps["speed"].rows) == 6 and len(exps["workspace"].rows) == 4
    assert exps["time-limit"].time_limits == (35.0, 30.0, 25.0, 20.0, 15.0, 10.0, 5.0)
    ab = exps["ablation"]
    cfgs = {m.name: ab.env_config(ab.rows[0], m) for m in ab.methods}
    assert cfgs["earl_with_ekf"].lost_pose_source == "ekf" and cfgs["karl_without_ekf"].lost_pose_source == "last"
    assert {m.name: m.policy for m in ab.methods}["karl_no_ekf"] == "karl_no_ekf"  # a trained ablation
    assert all(c.workspace == "W_KARL" and c.blackout_prob == 0.3 for c in cfgs.values())
    with pytest.raises(UnknownNameError, match="tracking-loss"):
        get_experiment("tracking_los")


def test_bad_experiment_files_fail_with_the_reason(tmp_path):
    base = "version = 1\n[methods.karl]\npolicy = 'karl'\n"
    bad_method = tmp_path / "a.toml"
    bad_method.write_text(base + "[experiments.x]\nmethods = ['nope']\nrows = [{ name = 'r', env = {} }]\n")
    with pytest.raises(ConfigError, match="unknown method 'nope'"):
        load_experiments(bad_method)
    bad_paper = tmp_path / "b.toml"
    bad_paper.write_text(base + "[experiments.x]\nmethods = ['karl']\nrows = [{ name = 'r', env = {} }]\n"
                         "paper = { karl = [1.0, 2.0] }\n")
    with pytest.raises(ConfigError, match="2 values, expected 1"):
        load_experiments(bad_paper)
    bad_env = tmp_path / "c.toml"
    bad_env.write_text(base + "[experiments.x]\nmethods = ['karl']\nrows = [{ name = 'r', env = { workspace = 'W_Z' } }]\n")
    with pytest.raises(UnknownNameError, match="W_Z"):
        load_experiments(bad_env)


def test_time_limit_rows_are_cumulative_successes_of_one_run():
    """Each row's success is the share of the 35 s run's episodes grasped within its limit: recomputed here
    from a separate run of the same keyed episodes (row 0, seed 0), so a wrong cut (or no cut) fails."""
    from karl.assets import policy_path
    from karl.control.policy import KarlPolicy
    from karl.eval.episodes import run_episodes
    from karl.eval.experiments import method_controller
    from karl.task.outcomes import OUTCOME_SUCCESS, OUTCOME_TIMEOUT

    res = run_experiment("time-limit", episodes=40, n_envs=40, judge="kinematic")
    assert res["judge"] == "kinematic" and res["conditions"]["limit_profile"] == "cell_safe"
    for method in ("earl", "karl"):
        rows = [c for c in res["rows"] if c["method"] == method]
        assert [c["time_limit_s"] for c in rows] == [35.0, 30.0, 25.0, 20.0, 15.0, 10.0, 5.0]
        for c in rows:
            total = sum(c[f"{k}_pct"] for k in ("success", "timeout", "collision", "tracking_failure", "grasp_failure"))
            assert total == pytest.approx(100.0)
            assert c["paper_success_pct"] is not None
            lo, hi = c["success_ci95"]
            assert lo <= c["success_pct"] <= hi
    exp = get_experiment("time-limit")
    method = next(m for m in exp.methods if m.name == "karl")
    controller, cfg = method_controller(method, KarlPolicy.load(policy_path(method.policy)),
                                        exp.env_config(exp.rows[0], method))
    ref = run_episodes(controller, cfg.replace(judge="kinematic"), 40, n_envs=40, seed=0, row=0)
    ok, t = ref.outcome_codes == OUTCOME_SUCCESS, ref.times_to_grasp
    rows = [c for c in res["rows"] if c["method"] == "karl"]
    for c in rows:
        within = ok & (t <= c["time_limit_s"])
        assert c["success_pct"] == pytest.approx(100 * within.mean()), c["time_limit_s"]
        late = ok & ~within  # grasped after the limit: timeouts of the shorter episode
        assert c["timeout_pct"] == pytest.approx(100 * ((ref.outcome_codes == OUTCOME_TIMEOUT) | late).mean())
    assert rows[0]["success_pct"] > rows[-1]["success_pct"]  # some grasps take longer than 5 s


def test_earl_loses_the_object_for_good_in_the_tracking_loss_row():
    """Experiment D on a reduced count: after a forced 1-3 s blackout EARL (no re-registration) never gets
    the pose back, KARL re-registers seeded by its EKF; the pooled row pools the rows' episodes."""
    res = run_experiment("tracking-loss", episodes=100, n_envs=50)  # physics judge; rows: 70 / 30 / 50
    cell = {(c["method"], c["row"]): c for c in res["rows"]}
    loss = {m: cell[(m, "tracking loss")] for m in ("earl", "karl")}
    # deterministic for the seed (every episode keyed); measured 28 % vs 8 % (the rest are mostly collisions of
    # the first milestone's policies, which were never trained on the real task)
    assert loss["earl"]["tracking_failure_pct"] >= 20.0, loss["earl"]
    assert loss["karl"]["tracking_failure_pct"] <= loss["earl"]["tracking_failure_pct"] - 10.0, loss
    line = cell[("earl", "line")]
    assert loss["earl"]["premature_grasp_pct"] > line["premature_grasp_pct"]  # closing on a stale pose
    n = res["episodes_per_row"]
    assert n == {"line": 70, "random": 30, "tracking loss": 50}
    for m in ("earl", "karl"):
        for key in ("success_pct", "tracking_failure_pct"):
            pooled = sum(cell[(m, r)][key] * k for r, k in n.items()) / sum(n.values())
            assert cell[(m, "overall")][key] == pytest.approx(pooled)
        assert cell[(m, "overall")]["episodes"] == 150


def test_methods_with_the_ekf_look_for_a_lost_object_and_the_others_do_not():
    """KARL, Old Cur., PBVS and EARL + EKF at test time run the look-at servo while lost; EARL and the two
    no-EKF variants leave the arm to their policy (config/experiments.toml)."""
    from karl.assets import policy_path
    from karl.control.policy import KarlPolicy
    from karl.eval.experiments import PBVS, method_controller

    exp = get_experiment("ablation")
    pbvs = next(m for m in get_experiment("tracking-loss").methods if m.policy == PBVS)
    got = {}
    for m in [*exp.methods, pbvs]:
        pol = None if m.policy == PBVS else KarlPolicy.load(policy_path(m.policy))
        _, cfg = method_controller(m, pol, exp.env_config(exp.rows[0], m))
        got[m.name] = cfg.lost_control
    assert got == {"earl": "policy", "earl_ekf": "look_at", "karl_no_ekf": "policy", "karl": "look_at",
                   "earl_with_ekf": "look_at", "karl_without_ekf": "policy", "pbvs": "look_at"}, got
