"""The `karl` command: help texts, clean errors for bad input, JSON output."""

import json

import pytest
from typer.testing import CliRunner

from karl_cli.main import app

runner = CliRunner()


def test_help_lists_every_command_group():
    r = runner.invoke(app, ["--help"])
    assert r.exit_code == 0
    for group in ("register", "grasps", "train", "eval", "run", "bench", "objects"):
        assert group in r.output
    assert "not implemented" not in r.output


@pytest.mark.parametrize("cmd,options", [
    (["train"], ["--stage", "--curriculum", "--resume", "--checkpoint-every"]),
    (["eval", "stage"], ["--policy", "--judge", "--episodes", "--object"]),
    (["run"], ["--registry", "--object", "--perception", "--controller", "--out"]),
    (["bench", "sim"], ["--envs", "--ppo-1024", "--repeats"]),
    (["objects"], ["list", "show", "sets"]),
    (["register"], ["--name", "--alias", "--units", "--force"]),
    (["grasps"], ["--n", "--registry", "--force"]),
])
def test_subcommand_help_shows_the_real_commands_options(cmd, options):
    """Each command's help lists its own options (a placeholder command has none of them)."""
    r = runner.invoke(app, [*cmd, "--help"], terminal_width=200)
    assert r.exit_code == 0 and "Usage" in r.output
    for opt in options:
        assert opt in r.output, (cmd, opt)


@pytest.mark.parametrize(
    "args,needle",
    [
        (["train", "--stage", "9"], "outside this curriculum"),
        (["train", "--curriculum", "gap"], "unknown curriculum 'gap'"),
        (["train", "--stage", "2", "--out", "/tmp/karl-no-such-run"], "karl train --stage 1"),
        (["run", "--robot", "panda", "--no-video"], "unknown robot 'panda'"),
        (["run", "--motion", "zigzag", "--no-video", "--perception", "oracle"], "unknown motion 'zigzag'"),
        (["run", "--object", "teapot", "--no-video"], "teapot"),
        (["eval", "stage", "5", "--policy", "/tmp/karl-missing.pt", "--episodes", "2"], "policy file not found"),
        (["bench", "sim", "--envs", "0"], "--envs must be ≥ 1 (got 0)"),
        (["train", "--stage", "3..1"], "reversed"),
    ],
)
def test_bad_input_is_one_clean_error_line(args, needle):
    r = runner.invoke(app, args)
    assert r.exit_code != 0
    assert needle in r.output
    assert "Traceback" not in r.output


def test_eval_experiment_writes_its_table(tmp_path):
    out = tmp_path / "tables" / "ablation.json"
    r = runner.invoke(app, ["eval", "ablation", "--episodes", "6", "--envs", "6", "--out", str(out), "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(out.read_text())
    assert res["experiment"] == "ablation" and len(res["rows"]) == 6
    assert [c["method"] for c in res["rows"]][:4] == ["earl", "earl_ekf", "karl_no_ekf", "karl"]
    assert not list(out.parent.glob("*.tmp"))


def test_eval_experiment_rejects_bad_counts():
    r = runner.invoke(app, ["eval", "speed", "--episodes", "0"])
    assert r.exit_code == 1 and "--episodes must be" in r.output and "Traceback" not in r.output


def test_run_json_summary_with_oracle_perception(tmp_path):
    r = runner.invoke(app, ["run", "--perception", "oracle", "--controller", "pbvs", "--no-video",
                            "--out", str(tmp_path), "--json", "--seed", "3"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout[r.stdout.index("{"):])
    assert summary["perception"] == "oracle" and summary["controller"] == "pbvs" and summary["seed"] == 3
    # what is printed is what is written, and both agree with the trace the file keeps
    written = json.loads((tmp_path / "summary.json").read_text())
    trace = written.pop("trace")
    assert written == summary
    dt = 1.0 / summary["control_hz"]
    assert len(trace) == round(summary["episode_time_s"] / dt)
    assert trace[-1]["dist"] == pytest.approx(summary["final_dist_m"])
    assert summary["frames_lost"] == sum(not t["visible"] for t in trace)
    # the outcome is the library's for the same episode, and consistent with the episode's numbers
    from karl.pipeline.run import run_episode

    direct = run_episode("soda can", perception="oracle", controller="pbvs", video=False, seed=3)
    assert direct["outcome"] == summary["outcome"] and direct["episode_time_s"] == summary["episode_time_s"]
    if summary["outcome"] == "success":
        assert summary["closures"] >= 1 and 0.57 < summary["time_to_grasp_s"] <= summary["episode_time_s"]
    else:
        assert summary["time_to_grasp_s"] is None
    if summary["outcome"] == "timeout":
        assert summary["episode_time_s"] == pytest.approx(35.0)
