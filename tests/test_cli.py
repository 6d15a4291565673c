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


@pytest.mark.parametrize("cmd", [["train", "--help"], ["eval", "stage", "--help"], ["run", "--help"],
                                 ["bench", "sim", "--help"], ["objects", "--help"]])
def test_subcommand_help(cmd):
    r = runner.invoke(app, cmd)
    assert r.exit_code == 0 and "Usage" in r.output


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
        (["bench", "sim", "--envs", "0"], "must be positive"),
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
                            "--out", str(tmp_path), "--json"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout[r.stdout.index("{"):])
    assert summary["perception"] == "oracle" and summary["outcome"] in (
        "success", "timeout", "collision", "tracking_failure", "grasp_failure")
    assert (tmp_path / "summary.json").is_file()
