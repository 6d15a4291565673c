"""`karl sweep`: one curriculum run per seed as Ray tasks on a local Ray, with its own run dir and resume."""

from __future__ import annotations

import importlib
import json
import os
import sys

import pytest
from typer.testing import CliRunner

from karl.control.sweep import parse_seeds, summarize, train_seed
from karl.errors import KarlError
from karl_cli.main import app

runner = CliRunner()


def _extra(module: str):
    """The optional extra's module; skipped where it is not installed, except in CI, which installs it."""
    return importlib.import_module(module) if os.environ.get("CI") else pytest.importorskip(module)


@pytest.mark.slow
@pytest.mark.timeout(600)  # ran past 300 s beside a two-process evaluation on the 2-core machine
def test_tiny_sweep_on_a_local_ray_then_resume(tmp_path):
    ray = _extra("ray")
    out = tmp_path / "sweep"
    r = runner.invoke(app, ["sweep", "--curriculum", "karl", "--seeds", "0..1", "--stage", "0", "--steps", "2048",
                            "--envs", "8", "--checkpoint-every", "1024", "--num-cpus", "2", "--out", str(out), "--json"])
    assert r.exit_code == 0, r.output
    assert not ray.is_initialized()  # the local Ray was shut down
    summary = json.loads(r.stdout[r.stdout.index("{"):])
    assert summary["ray"] == {"address": "local", "cpus": 2.0}
    assert summary["seeds"] == [0, 1] and summary["n_finished"] == 2 and summary["failed"] == {}
    assert [p["seed"] for p in summary["per_seed"]] == [0, 1]
    rates = [p["success_rate"] for p in summary["per_seed"]]
    assert summary["success_mean"] == pytest.approx(sum(rates) / 2)
    assert summary["success_std"] == pytest.approx(abs(rates[0] - rates[1]) / 2**0.5)
    for seed in (0, 1):
        sdir = out / f"seed{seed}" / "stage0"
        for f in ("policy.pt", "checkpoint.pt", "summary.json"):
            assert (sdir / f).is_file(), (seed, f)
        stage = json.loads((sdir / "summary.json").read_text())
        assert stage["seed"] == seed and stage["steps"] >= 2048 and stage["n_envs"] == 8
    on_disk = json.loads((out / "sweep.json").read_text())
    assert on_disk["per_seed"] == summary["per_seed"] and len(on_disk["runs"]) == 2

    # resume: a finished seed keeps its result; an interrupted one continues from its checkpoint
    finished = json.loads((out / "seed0" / "stage0" / "summary.json").read_text())
    again = train_seed("karl", [0], str(out / "seed0"), 0, steps=2048, n_envs=8, resume=True)
    assert again["stages"] == [finished]
    (out / "seed1" / "stage0" / "summary.json").unlink()
    (out / "seed1" / "stage0" / "policy.pt").unlink()
    cont = train_seed("karl", [0], str(out / "seed1"), 1, steps=2048, n_envs=8, resume=True)
    assert cont["stages"][0]["steps"] >= 2048 and (out / "seed1" / "stage0" / "policy.pt").is_file()


def test_parse_seeds():
    assert parse_seeds("0..4") == [0, 1, 2, 3, 4]
    assert parse_seeds("3") == [3]
    assert parse_seeds("0,2,7") == [0, 2, 7]
    for bad in ("a..b", "", "-1..2", "1,1", "4..2"):
        with pytest.raises(KarlError):
            parse_seeds(bad)


def test_summary_is_mean_and_sample_std_of_the_final_stage():
    def run(seed, rates):
        return {"seed": seed, "run_dir": f"d{seed}", "stages": [
            {"stage": i, "success_rate": v, "steps": 10, "wall_s": 1.0, "promoted": v > 0.5} for i, v in enumerate(rates)]}

    s = summarize("karl", [0, 1], [run(1, [0.2, 0.9]), run(0, [0.1, 0.5]), run(2, [0.3, 0.7])], {3: "boom"})
    assert [p["seed"] for p in s["per_seed"]] == [0, 1, 2] and s["seeds"] == [0, 1, 2, 3]
    assert s["success_mean"] == pytest.approx(0.7) and s["success_std"] == pytest.approx(0.2)
    assert s["per_stage"]["0"]["mean"] == pytest.approx(0.2) and s["failed"] == {"3": "boom"}
    assert s["per_seed"][1]["promoted"] == [False, True] and s["per_seed"][0]["steps"] == 20


@pytest.mark.parametrize("args,needle", [
    (["--seeds", "x"], "--seeds must be"),
    (["--stage", "9"], "outside this curriculum"),
    (["--curriculum", "gap"], "unknown curriculum 'gap'"),
    (["--steps", "0"], "--steps must be ≥ 1 (got 0)"),
])
def test_bad_sweep_input_is_one_clean_error_line(args, needle):
    r = runner.invoke(app, ["sweep", *args])
    assert r.exit_code == 1 and needle in r.output and "Traceback" not in r.output


def test_sweep_without_the_extra_is_one_line(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray → ImportError
    r = runner.invoke(app, ["sweep", "--seeds", "0..1", "--out", str(tmp_path)])
    assert r.exit_code == 1
    assert 'pip install "karl[sweep]"' in r.output and "Traceback" not in r.output
