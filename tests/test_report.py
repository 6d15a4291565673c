"""`karl eval all`'s report, plots and failure recordings, through the library and the CLI."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from karl.eval.episodes import run_episodes
from karl.eval.experiments import get_experiment, method_controller
from karl.eval.failures import failed_episodes, replay_episode
from karl.eval.report import run_all, write_report
from karl_cli.main import app

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def report(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("report")
    run_all(out, tables=("time-limit",), episodes=6, n_envs=6, judge="kinematic", objects="soda can")
    return out


def test_report_files_tables_and_paper_numbers(report: Path) -> None:
    res = json.loads((report / "time-limit.json").read_text())
    # three methods × seven limits, every cell with 6 episodes
    assert [c["method"] for c in res["rows"]].count("pbvs") == 7
    assert len(res["rows"]) == 21 and all(c["episodes"] == 6 for c in res["rows"])
    karl35 = next(c for c in res["rows"] if c["method"] == "karl" and c["time_limit_s"] == 35.0)
    assert karl35["paper_success_pct"] == 96.89 and karl35["paper_timeout_pct"] == 2.32
    karl15 = next(c for c in res["rows"] if c["method"] == "karl" and c["time_limit_s"] == 15.0)
    assert karl15["paper_timeout_pct"] is None  # the paper gives the other outcomes at 35 s only
    # a tighter limit never has more successes than a looser one (same episodes, one run per method)
    for m in ("earl", "karl", "pbvs"):
        s = [c["success_pct"] for c in res["rows"] if c["method"] == m]
        assert s == sorted(s, reverse=True)
    rows = list(csv.DictReader((report / "time-limit.csv").open()))
    assert len(rows) == 21 and float(rows[0]["success_ci95_hi"]) >= float(rows[0]["success_pct"])
    md = (report / "report.md").read_text()
    assert "B: success within a time limit" in md and "96.89" in md and "soda can" in md and "kinematic" in md
    # when and from which code the table was measured (a folder can hold tables of several runs)
    m = res["measured"]
    assert m["started"] <= m["finished"] and m["mujoco"] and m["git_dirty"] in (True, False, None)
    if m["git_commit"]:
        assert f"; measured {m['finished'][:10]} at {m['git_commit'][:7]}" in md
    png = report / "success_within_time.png"
    assert png.read_bytes()[:8] == PNG and png.stat().st_size > 5000


def test_report_rebuilds_from_json_alone(report: Path) -> None:
    (report / "report.md").unlink()
    (report / "success_within_time.png").unlink()
    write_report(report)
    assert (report / "report.md").is_file() and (report / "success_within_time.png").is_file()
    md = (report / "report.md").read_text()
    assert "measured in more than one run" not in md
    # the methods of the table with their own settings: who looks for a lost object with the servo
    assert "| `karl` | KARL | `karl` | lost_control = look_at |" in md and "| `earl` | EARL | `earl` | – |" in md


def test_readme_block_carries_rows_seed_spread_and_shipped_seeds(report: Path, tmp_path: Path) -> None:
    """The README's generated block: one line per row, the seed spread when the folder has one, and the
    training seed of every evaluated policy; the text around the markers is kept."""
    import shutil

    from karl.eval.report import README_BEGIN, README_END, update_readme

    folder = tmp_path / "rep"
    shutil.copytree(report, folder)
    spread = {m: {"success_pct": {"mean": mean, "std": std, "n": 3}} for m, mean, std in
              (("karl", 91.6, 1.04), ("earl", 64.67, 4.83))}
    (folder / "seeds.json").write_text(json.dumps({"spread": spread}))
    readme = tmp_path / "README.md"
    readme.write_text(f"head\n{README_BEGIN}\nold\n{README_END}\ntail\n")
    update_readme(readme, folder, "rep")
    text = readme.read_text()
    assert text.startswith("head\n") and text.endswith("tail\n") and "\nold\n" not in text
    block = text.split(README_BEGIN)[1].split(README_END)[0]
    assert block.count("| B | ") == 7
    assert "| 91.6 ± 1.0 (3 seeds) | 64.7 ± 4.8 (3 seeds) |" in block
    run = json.loads((folder / "run.json").read_text())
    karl = next(p for p in run["policies"] if "karl" in p["methods"])
    assert f"`{Path(karl['file']).name}` training seed {karl['training_seed']}" in block


def test_report_says_which_tables_came_from_another_run(report: Path, tmp_path: Path) -> None:
    """A folder holding tables of two runs (one re-run later) says so, naming the re-run table's date."""
    import shutil

    mixed = tmp_path / "mixed"
    shutil.copytree(report, mixed)
    old = json.loads((mixed / "time-limit.json").read_text())
    m = old.pop("measured")
    (mixed / "time-limit-before.json").write_text(json.dumps(old))  # a table of the earlier run: no stamp
    write_report(mixed)
    md = (mixed / "report.md").read_text()
    assert f"measured in more than one run: time-limit {m['finished'][:10]}" in md


def test_eval_all_refuses_bad_inputs_before_work(tmp_path: Path) -> None:
    f = tmp_path / "file"
    f.write_text("x")
    r = CliRunner().invoke(app, ["eval", "all", "--out", str(f)])
    assert r.exit_code == 1 and "is a file" in r.output
    r = CliRunner().invoke(app, ["eval", "all", "--out", str(tmp_path / "r"), "--tables", "speed,nope"])
    assert r.exit_code == 1 and "nope" in r.output and not (tmp_path / "r").exists()
    r = CliRunner().invoke(app, ["eval", "all", "--out", str(tmp_path / "r"), "--seed-policy", "karl"])
    assert r.exit_code == 1 and "METHOD=FILE" in r.output


def test_failed_episode_replays_alone_with_same_outcome(tmp_path: Path) -> None:
    """Episode k re-simulated in a one-env batch meets the same start, motion and noise: with the
    (deterministic, per-env) PBVS controller it ends the same way at the same time."""
    exp = get_experiment("tracking-loss")
    method = next(m for m in exp.methods if m.policy == "pbvs")
    controller, cfg = method_controller(method, None, exp.env_config(exp.rows[2], method))
    cfg = cfg.replace(object="soda can", judge="kinematic", episode_time=12.0)
    res = run_episodes(controller, cfg, 4, n_envs=4, seed=3, row=7)
    k = 2
    log = replay_episode(controller, cfg, seed=3, row=7, episode=k,
                         video=tmp_path / "ep.mp4", size=(60, 80))
    from karl.task.outcomes import OUTCOME_NAMES

    assert log["outcome"] == OUTCOME_NAMES[int(res.outcome_codes[k])]
    if np.isfinite(res.times_to_grasp[k]):
        closed = [e for e in log["events"] if e["event"] == "closure judged" and e["kinematic_ok"]]
        assert closed, log["events"]
    assert log["events"][-1]["event"] == "outcome"
    assert any(e["event"] == "blackout" for e in log["events"])  # the loss row forces one
    assert (tmp_path / "ep.mp4").stat().st_size > 1000
    assert failed_episodes(np.array([1, 2, 1, 3, 4]), 2) == [(1, "timeout"), (3, "collision")]


def test_collision_breakdown_counts_what_each_collision_touched() -> None:
    from karl.eval.episodes import EvalResult, collision_breakdown
    from karl.eval.report import collisions_markdown
    from karl.task.outcomes import OUTCOME_COLLISION, OUTCOME_SUCCESS

    codes = np.array([OUTCOME_SUCCESS] * 6 + [OUTCOME_COLLISION] * 4)
    kinds = np.array([0] * 6 + [1, 1, 1, 4])  # three palm-object, one arm-table
    res = EvalResult(10, 0.0, codes, np.zeros(10), np.zeros(10, bool), np.zeros(10), np.zeros(10, int),
                     np.zeros(10, int), {}, kinds)
    b = collision_breakdown(res)
    assert b == {"hand_object": 30.0, "arm_static": 10.0}
    md = collisions_markdown([{"row": "15 cm/s", "label": "KARL", "collisions_by_kind_pct": b}])
    assert "| hand object | arm static |" in md[3] and md[-1] == "| 15 cm/s | KARL | 30.0 | 10.0 |"
    assert collisions_markdown([{"row": "x", "label": "EARL"}]) == []  # tables from before the breakdown


def test_collision_phases_say_when_each_collision_happened() -> None:
    from karl.eval.episodes import EvalResult, collision_phases, summarise
    from karl.eval.report import collisions_markdown
    from karl.task.grasp_event import PHASE_CLOSING, PHASE_OPEN, PHASE_REOPENING
    from karl.task.outcomes import OUTCOME_COLLISION, OUTCOME_SUCCESS

    codes = np.array([OUTCOME_SUCCESS] * 5 + [OUTCOME_COLLISION] * 5)
    phases = np.array([-1] * 5 + [PHASE_CLOSING, PHASE_CLOSING, PHASE_CLOSING, PHASE_OPEN, PHASE_REOPENING])
    res = EvalResult(10, 0.0, codes, np.zeros(10), np.zeros(10, bool), np.zeros(10), np.zeros(10, int),
                     np.zeros(10, int), {}, np.array([0] * 5 + [1] * 5), phases)
    assert collision_phases(res) == {"open": 10.0, "closing": 30.0, "reopening": 10.0}
    s = summarise(res)
    assert s["collisions_by_phase_pct"] == collision_phases(res) and s["collisions_by_kind_pct"] == {"hand_object": 50.0}
    md = collisions_markdown([{"row": "15 cm/s", "label": "KARL", **s}])
    assert md[3] == "| row | method | hand object | in approach | in closing | in reopening |"
    assert md[-1] == "| 15 cm/s | KARL | 50.0 | 10.0 | 30.0 | 10.0 |"


def test_seed_spread_runs_each_seed_policy_and_gives_mean_and_std(report: Path, tmp_path: Path) -> None:
    """The seed spread: one row per seed policy on the final-stage distribution, and per method the
    mean ± sample std of each rate (two copies of one policy: std 0; one policy: no std); run_all adds it
    to a report folder that holds tables."""
    import shutil

    from karl.assets import policy_path
    from karl.eval.report import seed_spread

    karl, earl = policy_path("karl"), policy_path("earl")
    res = seed_spread({"karl": [karl, karl], "earl": [earl]}, episodes=6, n_envs=6, judge="kinematic")
    assert [r["method"] for r in res["rows"]] == ["karl", "karl", "earl"]
    assert all(r["episodes"] == 6 for r in res["rows"]) and len(res["objects"]) == 6
    k = res["spread"]["karl"]["success_pct"]
    assert k["n"] == 2 and k["std"] == 0.0 and k["mean"] == res["rows"][0]["success_pct"]
    e = res["spread"]["earl"]["success_pct"]
    assert e["n"] == 1 and e["std"] is None and e["mean"] == res["rows"][2]["success_pct"]
    out = tmp_path / "rep"
    shutil.copytree(report, out)
    run_all(out, tables=(), episodes=6, n_envs=6, judge="kinematic", objects="soda can",
            seed_policies={"karl": [karl, karl]})
    assert json.loads((out / "seeds.json").read_text())["spread"]["karl"]["success_pct"]["n"] == 2
    assert "± 0.0" in (out / "report.md").read_text()


def test_run_json_records_each_table_as_it_lands(tmp_path: Path) -> None:
    """A run that fails after a table (here the seed spread, on a method the table has not) leaves a
    run.json naming that table and its conditions."""
    from karl.assets import policy_path
    from karl.errors import KarlError

    out = tmp_path / "rep"
    with pytest.raises(KarlError, match="not a method"):
        run_all(out, tables=("time-limit",), episodes=2, n_envs=2, judge="kinematic", objects="soda can",
                seed_policies={"nope": [policy_path("karl")]})
    run = json.loads((out / "run.json").read_text())
    assert run["tables"] == ["time-limit"] and run["seed"] == 0 and "finished" not in run


def test_physics_tables_name_their_finger_stall_and_runs_of_two_rules_do_not_merge(tmp_path: Path) -> None:
    """The physics judge's finger-stall rule (robot.toml [grasp_judge]) is part of a table's conditions
    and of its report line; a folder holding tables of one rule refuses a run of the other."""
    from karl.errors import KarlError
    from karl.eval.episodes import conditions
    from karl.eval.report import _merge_run, conditions_line
    from karl.task.config import load_env_config

    cfg = load_env_config()
    c = conditions(cfg.replace(judge="physics"), "soda can")
    assert c["finger_stall"] == "hold"
    assert "finger_stall" not in conditions(cfg.replace(judge="kinematic"), "soda can")
    assert "physics-judged grasps (finger stall: hold);" in conditions_line({"judge": "physics", "conditions": c})
    old = {k: v for k, v in c.items() if k != "finger_stall"}  # a table from before the rule was recorded
    assert "physics-judged grasps (finger stall: push);" in conditions_line({"judge": "physics", "conditions": old})
    assert "finger stall" not in conditions_line({"judge": "kinematic", "conditions": old})
    run = tmp_path / "run.json"
    base = {"started": "2026-12-25 06:00:00", "seed": 0, "judge": "physics", "episodes": 2, "objects": "builtin",
            "tables": ["speed"], "policies": []}
    run.write_text(json.dumps({**base, "finger_stall": "push"}))
    with pytest.raises(KarlError, match="finger_stall 'push', not 'hold'"):
        _merge_run(run, {**base, "finger_stall": "hold", "tables": ["workspace"]})
    merged = _merge_run(run, {**base, "finger_stall": "push", "tables": ["workspace"]})
    assert merged["tables"] == ["speed", "workspace"]
