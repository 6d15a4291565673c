"""`karl bench judge`'s report: structure and bookkeeping (not its figures: those are measurements)."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from karl.bench.judge import TARGET_DISAGREEMENT_PCT, agreement, bench_judge
from karl.eval.stats import wilson_interval
from karl_cli.main import app

CONFUSION = ("kin_pass_phys_pass", "kin_pass_phys_fail", "kin_fail_phys_pass", "kin_fail_phys_fail")


@pytest.fixture(scope="module")
def report():
    """Real MuJoCo: two objects, a few PBVS episodes each, physics judge vs kinematic judge."""
    return bench_judge(episodes=6, objects="cylinder, box", controller="pbvs", n_envs=6, seed=0)


def _check_counts(r: dict) -> None:
    n = r["closures"]
    assert r["agree"] + r["disagree"] == n == sum(r["confusion"][k] for k in CONFUSION)
    assert r["agree"] == r["confusion"]["kin_pass_phys_pass"] + r["confusion"]["kin_fail_phys_fail"]
    fails = r["confusion"]["kin_pass_phys_fail"] + r["confusion"]["kin_fail_phys_fail"]
    assert sum(r["physics_failure_reasons"].values()) == fails
    assert sum(r["physics_failure_reasons_when_kinematic_passed"].values()) == r["confusion"]["kin_pass_phys_fail"]
    assert r["closures_unfinished"] >= 0
    if n:
        for key in ("agreement_pct", "disagreement_pct", "kinematic_pass_pct", "physics_pass_pct"):
            assert 0.0 <= r[key] <= 100.0
        assert r["agreement_pct"] + r["disagreement_pct"] == pytest.approx(100.0)
        lo, hi = r["disagreement_ci95_pct"]
        assert 0.0 <= lo <= r["disagreement_pct"] <= hi <= 100.0
        assert r["within_target"] == (r["disagreement_pct"] <= TARGET_DISAGREEMENT_PCT)


def test_report_counts_add_up_pooled_and_per_object(report):
    r = report
    assert r["conditions"]["objects"] == ["cylinder", "box"]
    assert r["conditions"]["limit_profile"] == "cell_safe" and r["conditions"]["controller"] == "pbvs"
    assert r["closures"] > 0  # PBVS closes on the primitives within a few episodes
    _check_counts(r)
    per = r["per_object"]
    assert set(per) == {"cylinder", "box"}
    for obj in per.values():
        _check_counts(obj)
        # every started closure either got both verdicts or was cut short by the episode's end
        assert obj["closures"] + obj["closures_unfinished"] == obj["runs"]["physics"]["closures_started"]
        assert obj["runs"]["physics"]["episodes"] == obj["runs"]["kinematic"]["episodes"] == 6
        for judge in ("physics", "kinematic"):
            assert sum(obj["runs"][judge]["outcomes_pct"].values()) == pytest.approx(100.0)
    assert r["closures"] == sum(o["closures"] for o in per.values())
    assert r["disagree"] == sum(o["disagree"] for o in per.values())
    json.dumps(r)  # JSON-able as written to docs/bench/judge.json


def test_cost_of_judging_in_physics_is_reported(report):
    c = report["cost"]
    assert 0.0 < c["env_steps_with_physics_session_pct"] <= 100.0
    assert c["physics_sessions"] >= report["closures"]  # one session per started closure
    assert c["physics_ms_per_session_step"] > 0 and c["us_per_env_step_kinematic_run"] > 0
    assert c["us_per_physics_judged_env_step"] > c["us_per_env_step_kinematic_run"]
    assert 0.0 <= c["physics_share_of_step_time_pct"] <= 100.0


def test_agreement_table_of_a_known_log():
    log = [("o", 0, True, True, "held"), ("o", 1, True, False, "closure:no_contact"),
           ("o", 2, True, False, "not_lifted"), ("o", 3, False, True, "held"), ("o", 4, False, False, "one_pad"),
           ("o", 5, True, True, "held"), ("o", 6, True, False, "closure:no_contact")]
    a = agreement(log)
    assert a["confusion"] == {"kin_pass_phys_pass": 2, "kin_pass_phys_fail": 3, "kin_fail_phys_pass": 1,
                              "kin_fail_phys_fail": 1}
    assert (a["closures"], a["agree"], a["disagree"]) == (7, 3, 4)
    assert a["disagreement_pct"] == pytest.approx(400 / 7)
    lo, hi = wilson_interval(4, 7)
    assert a["disagreement_ci95_pct"] == pytest.approx([100 * lo, 100 * hi])
    assert a["physics_failure_reasons"] == {"closure:no_contact": 2, "not_lifted": 1, "one_pad": 1}
    assert a["physics_failure_reasons_when_kinematic_passed"] == {"closure:no_contact": 2, "not_lifted": 1}
    assert a["within_target"] is False
    empty = agreement([])
    assert empty["closures"] == 0 and empty["disagreement_pct"] is None
    assert empty["disagreement_ci95_pct"] == [None, None]


def test_cli_rejects_an_unknown_controller_in_one_line():
    r = CliRunner().invoke(app, ["bench", "judge", "--controller", "joystick", "--episodes", "2"])
    assert r.exit_code != 0 and "pbvs, policy" in r.output and "Traceback" not in r.output


def test_collision_bench_describes_every_first_collision():
    from karl.bench.collisions import collisions

    out = collisions(objects="soda can", episodes=3, n_envs=3)
    s = out["summary"]
    assert s["episodes"] == 3 and sum(s["outcomes"].values()) == 3
    assert len(out["collisions"]) == s["outcomes"].get("collision", 0) == sum(s["by_phase"].values())
    for r in out["collisions"]:
        assert r["phase"] in ("open", "closing", "reopening") and r["geoms"] and len(r["offset_mm"]) == 3


def test_collision_description_names_the_phase_the_geoms_and_the_speeds():
    """An arm driven into the table during the approach: described as an arm collision in phase ``open``,
    with the touching link named and the TCP's speed measured."""
    from karl.bench.collisions import _describe
    from karl.task.vec_env import KarlVecEnv

    env = KarlVecEnv(1, seed=0)
    env.reset()
    sim = env.sim
    sim.q[0] = sim.home + np.array([0.0, 0.9, 0.0, 0.0, 0.0, 0.0])
    a = np.zeros((1, 7), np.float32)
    a[0, 1] = 1.0
    for _ in range(40):
        r = sim.step(a)
        if r.terminated[0]:
            break
    d = _describe(sim, 0, sim.obj.name, sim.cfg.dt)
    assert d["phase"] == "open" and d["kind"] == "arm_object" and d["closures"] == 0
    assert any("link" in g for g in d["geoms"]) and d["v_tcp"] > 0.01 and not d["spike"]
