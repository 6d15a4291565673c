"""`karl bench losses`: the per-episode records of a tracking-loss row, their causes and tables."""

import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from karl.assets import policy_path
from karl.bench.losses import CAUSES, bench_losses, collision_timing, summarise_records, tracking_failure_cause
from karl.control.policy import KarlPolicy
from karl.eval.episodes import run_episodes
from karl.eval.experiments import get_experiment, method_controller
from karl.task.outcomes import OUTCOME_NAMES
from karl_cli.main import app


def _rec(**kw):
    base = {"object": "soda can", "episode": 0, "outcome": "tracking_failure", "t_end_s": 5.0,
            "blackout_start_s": 1.0, "blackout_end_s": 3.0, "blackout_length_s": 2.0, "visible": False,
            "reregistering": False, "registrations": 0, "recoveries": 0, "lost_search_s": 3.05,
            "ekf_pos_err_m": 0.2, "ekf_sigma3_m": 0.08, "disruptive": False, "spikes": 0, "phase_at_end": 0,
            "collision_phase": -1}
    return {**base, **kw}


def test_causes_and_collision_timing_follow_their_definitions():
    assert tracking_failure_cause(_rec(visible=True, reregistering=True)) == "reregistering"
    assert tracking_failure_cause(_rec(visible=True)) == "in_view_unregistered"
    assert tracking_failure_cause(_rec(ekf_pos_err_m=0.06)) == "out_of_view_estimate_off"
    assert tracking_failure_cause(_rec(ekf_pos_err_m=0.04)) == "out_of_view_estimate_on"
    assert collision_timing(_rec(t_end_s=0.5)) == "before_blackout"
    assert collision_timing(_rec(t_end_s=2.0)) == "during_blackout"
    assert collision_timing(_rec(t_end_s=3.0)) == "after_blackout"  # the window is [start, end)
    assert collision_timing(_rec(blackout_start_s=math.inf, blackout_end_s=math.inf)) == "no_blackout"
    recs = [_rec(), _rec(outcome="success", blackout_length_s=1.2), _rec(outcome="collision", t_end_s=3.5),
            _rec(outcome="success", blackout_length_s=2.9, disruptive=True)]
    s = summarise_records(recs)
    assert s["episodes"] == 4 and s["outcomes"]["success"]["k"] == 2
    assert s["tracking_failure_causes"] == {**{c: 0 for c in CAUSES}, "out_of_view_estimate_off": 1}
    assert s["collision_timing"] == {"after_blackout": 1}
    assert s["collision_after_blackout_s"]["p50"] == pytest.approx(0.5)
    assert s["by_blackout_length"]["1-1.5 s"]["success"]["k"] == 1
    assert s["by_blackout_length"]["2.5-3 s"]["success"]["k"] == 1  # 3 s itself falls in the last bin
    assert s["by_motion"]["disruptive"]["success"]["n"] == 1


def test_a_row_runs_the_tables_episodes_and_records_each_one():
    """Four KARL episodes of D's loss row on the soda can: the same outcomes as ``run_episodes`` gives for that
    cell's keys, one record each, every blackout 1–3 s long and begun by 4 s."""
    res = bench_losses(method="karl", objects="soda can", episodes=4, seed=5000, n_envs=4)
    recs = res["records"]
    assert [r["episode"] for r in recs] == [0, 1, 2, 3]
    exp = get_experiment("tracking-loss")
    r_i = [r.name for r in exp.rows].index("tracking loss")
    m = next(m for m in exp.methods if m.name == "karl")
    ctrl, cfg = method_controller(m, KarlPolicy.load(policy_path("karl")), exp.env_config(exp.rows[r_i], m))
    direct = run_episodes(ctrl, cfg.replace(judge="physics", object="soda can"), 4, n_envs=4, seed=5000,
                          row=100 * r_i)
    assert [r["outcome"] for r in recs] == [OUTCOME_NAMES[int(c)] for c in direct.outcome_codes]
    for r in recs:
        if r["t_end_s"] >= 4.0:
            assert 1.0 - 1e-9 <= r["blackout_start_s"] <= 4.0 + 1e-9
            assert 1.0 - 1e-9 <= r["blackout_length_s"] <= 3.0 + 1e-9
            np.testing.assert_allclose(r["blackout_end_s"] - r["blackout_start_s"], r["blackout_length_s"])
        assert r["ekf_pos_err_m"] >= 0.0 and r["registrations"] >= r["recoveries"] >= 0
        assert r["closures"] >= r["failed_grasps"] >= 0 and r["premature_grasps"] >= 0
        assert (r["collision_kind"] == "none") == (r["outcome"] != "collision")
        if r["outcome"] == "success":  # the last closure held
            assert r["closures"] == r["failed_grasps"] + 1 and r["grasp_index"] >= 0
    s = res["summary"]
    assert sum(v["k"] for v in s["outcomes"].values()) == 4
    assert s["closures_per_episode"] == np.mean([r["closures"] for r in recs])
    assert s["by_object"]["soda can"]["collision"]["n"] == 4


def test_closure_records_account_for_every_judged_closure_of_each_episode():
    """Six KARL episodes of D's loss row on the milk carton, physics judge: each episode's failed grasps are its
    closure records physics failed, each success has one held record, every record was judged inside its
    episode after the fingers' closing time, and the summary counts the same closures."""
    res = bench_losses(method="karl", objects="milk carton", episodes=6, seed=5000, n_envs=6)
    recs, closures = res["records"], res["closure_records"]
    assert closures and any(not c["physics_ok"] for c in closures)
    for r in recs:
        mine = [c for c in closures if c["episode"] == r["episode"]]
        assert sum(not c["physics_ok"] for c in mine) == r["failed_grasps"]
        assert sum(c["physics_ok"] for c in mine) == (1 if r["outcome"] == "success" else 0)
        for c in mine:
            assert 0.0 <= c["t_start_s"] and c["t_start_s"] + 0.5 <= c["t_judged_s"] <= r["t_end_s"] + 1e-9
            assert c["grasp_index"] >= 0 and c["dist_est_m"] >= 0.0 and c["dist_true_m"] >= 0.0
            assert math.isfinite(c["rot_err_rad"]) and c["rel_speed_m_s"] >= 0.0
            assert (c["reason"] == "held") == c["physics_ok"] and c["reason"]
    s = res["summary"]["closures"]
    assert s["all"]["closures"] == len(closures) == s["by_object"]["milk carton"]["closures"]
    assert s["all"]["held"]["k"] == sum(r["outcome"] == "success" for r in recs)
    assert sum(s["all"]["failure_reasons"].values()) == sum(r["failed_grasps"] for r in recs)
    # the shipped policy's failed closures begin farther from the grasp than its held ones
    d = s["all"]["start_dist_est_m"]
    assert d["failed"]["p50"] > d["held"]["p50"] + 0.01


def test_a_replayed_failure_log_says_where_each_closure_began():
    """The failure recorder's event log (``karl eval --record-failures``) carries the same closure records: the
    first milk-carton episode of the test above, re-simulated alone, logs its two failed closures and the held
    one with when each began, its grasp and the keypoint distance then."""
    from karl.eval.failures import replay_episode

    exp = get_experiment("tracking-loss")
    r_i = [r.name for r in exp.rows].index("tracking loss")
    m = next(m for m in exp.methods if m.name == "karl")
    ctrl, cfg = method_controller(m, KarlPolicy.load(policy_path("karl")), exp.env_config(exp.rows[r_i], m))
    log = replay_episode(ctrl, cfg.replace(judge="physics", object="milk carton"), seed=5000, row=100 * r_i,
                         episode=0, video=None)
    judged = [e for e in log["events"] if e["event"] == "closure judged"]
    direct = bench_losses(method="karl", objects="milk carton", episodes=1, seed=5000, n_envs=1)
    assert len(judged) >= 2 and not judged[0]["physics_ok"]
    assert [e["physics_ok"] for e in judged] == [c["physics_ok"] for c in direct["closure_records"]]
    assert log["outcome"] == direct["records"][0]["outcome"]
    for e, c in zip(judged, direct["closure_records"]):
        assert e["began_s"] == c["t_start_s"] < e["t"] and e["grasp_index"] == c["grasp_index"]
        assert e["start_dist_m"] == pytest.approx(c["dist_true_m"], abs=1e-4)


def test_an_object_of_a_row_with_its_own_objects_meets_that_rows_episodes():
    """``--object`` on the per-object table's row picks that object out of the row's own set, keyed as the
    table keys it (its index in the row's set), and an object outside the set is refused before any work."""
    kw = dict(experiment="objects", row="built-in objects", episodes=2, n_envs=2, judge="kinematic")
    res = bench_losses(objects="soda can", **kw)
    assert res["objects"] == ["soda can"] and {r["object"] for r in res["records"]} == {"soda can"}
    whole = bench_losses(**kw)
    assert len(whole["objects"]) == 6 and whole["objects"].index("soda can") > 0
    assert res["records"] == [r for r in whole["records"] if r["object"] == "soda can"]
    r = CliRunner().invoke(app, ["bench", "losses", "--experiment", "objects", "--row", "held-out shapes",
                                 "--object", "soda can", "--episodes", "1"])
    assert r.exit_code != 0 and "is not among them" in r.output and "soda can" in r.output


def test_cli_rejects_a_bad_row_and_a_missing_policy_in_one_line():
    runner = CliRunner()
    r = runner.invoke(app, ["bench", "losses", "--row", "nope", "--episodes", "1"])
    assert r.exit_code != 0 and "no row 'nope'" in r.output and "tracking loss" in r.output
    r = runner.invoke(app, ["bench", "losses", "--policy", "/nonexistent.pt", "--json"])
    assert r.exit_code != 0 and "no such file" in r.output
    r = runner.invoke(app, ["bench", "losses", "--episodes", "0"])
    assert r.exit_code != 0 and "--episodes must be ≥ 1" in r.output
    assert not any(line.startswith("{") for line in r.output.splitlines())  # nothing half-written


def test_cli_json_is_strict_and_holds_one_record_per_episode():
    r = CliRunner().invoke(app, ["bench", "losses", "--object", "soda can", "--episodes", "2", "--envs", "2",
                                 "--judge", "kinematic", "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output, parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"))
    assert len(res["records"]) == 2 and res["summary"]["episodes"] == 2 and res["judge"] == "kinematic"
