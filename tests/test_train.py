"""A few-thousand-step training smoke run, resume, policy files, and the shipped policies."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from karl.control.curriculum import load_curriculum
from karl.control.policy import KarlPolicy, PolicyFileError, read_policy_file
from karl.control.train import parse_stage_range, train_stage, train_stages
from karl.errors import KarlError

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    cur = load_curriculum("karl")
    summary = train_stage(cur, 0, out, steps=2048, n_envs=16, seed=0, checkpoint_every=1024, tensorboard=False)
    return cur, out, summary


def test_smoke_training_writes_policy_summary_and_checkpoint(tiny_run):
    cur, out, summary = tiny_run
    assert summary["steps"] >= 2048
    for f in ("policy.pt", "checkpoint.pt", "summary.json"):
        assert (out / "stage0" / f).is_file()
    assert json.loads((out / "stage0" / "summary.json").read_text())["stage"] == 0
    pol = KarlPolicy.load(out / "stage0" / "policy.pt")
    assert pol.obs_layout == 2  # new policies read the layout with the EKF's uncertainty
    a = pol.act(np.zeros((5, 51), np.float32))
    assert a.shape == (5, 7) and np.all(np.abs(a) <= 1)


def test_resume_continues_from_the_checkpoint(tiny_run):
    cur, out, _ = tiny_run
    s = train_stage(cur, 0, out, steps=3072, n_envs=16, seed=0, resume=True, tensorboard=False)
    assert 3072 <= s["steps"] < 3072 + 16 * cur.ppo.n_steps  # continued, not restarted
    s2 = train_stages(cur, [0], out, steps=3072, n_envs=16, seed=0, resume=True, tensorboard=False)
    assert s2[0]["steps"] == s["steps"]  # already done: nothing retrained


def test_next_stage_starts_from_previous_policy_or_explains(tmp_path: Path, tiny_run):
    cur, out, _ = tiny_run
    with pytest.raises(KarlError, match="karl train --stage 0"):
        train_stage(cur, 1, tmp_path, steps=512, n_envs=8)
    s = train_stage(cur, 1, out, steps=1024, n_envs=16, seed=0, tensorboard=False)
    assert s["init_policy"].endswith("stage0/policy.pt")


def test_stage_ranges():
    assert parse_stage_range("0..5", 6) == [0, 1, 2, 3, 4, 5]
    assert parse_stage_range("3", 6) == [3]
    for bad in ("6", "2..1", "x", "0..9"):
        with pytest.raises(KarlError):
            parse_stage_range(bad, 6)


def test_corrupt_and_mismatched_policy_files_are_clear_errors(tmp_path: Path, tiny_run):
    _, out, _ = tiny_run
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a torch file")
    with pytest.raises(PolicyFileError, match="not a readable karl policy"):
        KarlPolicy.load(junk)
    data = read_policy_file(out / "stage0" / "policy.pt")
    data["obs_dim"] = 12
    bad = tmp_path / "bad.pt"
    torch.save(data, bad)
    with pytest.raises(PolicyFileError, match="obs 12"):
        KarlPolicy.load(bad)
    with pytest.raises(PolicyFileError, match="not found"):
        KarlPolicy.load(tmp_path / "missing.pt")
