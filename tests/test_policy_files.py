"""Policy files: weights checksum, provenance, umask, re-saving and shipping older runs (fast, no training)."""

from __future__ import annotations

import hashlib
import json
import logging
import os
import struct
from pathlib import Path

import numpy as np
import pytest
import torch

from karl.assets import policy_path
from karl.control import provenance as prov
from karl.control.policy import (
    CHECKSUM_KEY,
    KarlPolicy,
    PolicyFileError,
    read_policy_file,
    resave_policy_file,
    save_policy_file,
)


def _payload(**meta) -> dict:
    """The shipped KARL policy's contents without format and checksum (as training hands them over)."""
    data = torch.load(policy_path("karl"), weights_only=True)
    data = {k: v for k, v in data.items() if k not in ("format", CHECKSUM_KEY)}
    data["meta"] = {k: v for k, v in data["meta"].items() if k != "provenance"} | meta
    return data


def _legacy_file(path: Path) -> Path:
    """A file as the code before checksums wrote it: format, no checksum, no provenance."""
    torch.save({"format": "karl-policy-v1", **_payload()}, path)
    return path


@pytest.mark.parametrize("umask", [0o022, 0o002, 0o077])
def test_saved_files_follow_the_umask_and_leave_no_temporary_file(tmp_path, umask):
    old = os.umask(umask)
    try:
        save_policy_file(tmp_path / "p.pt", _payload())
    finally:
        os.umask(old)
    assert (tmp_path / "p.pt").stat().st_mode & 0o777 == 0o666 & ~umask
    assert [p.name for p in tmp_path.iterdir()] == ["p.pt"]


def test_the_checksum_covers_weights_and_normalisation_but_not_meta():
    a = _payload()
    base = prov.weights_checksum(a)
    assert base == prov.weights_checksum({**a, "meta": {"other": 1}})
    b = dict(a, policy_state=dict(a["policy_state"]))
    w = b["policy_state"]["action_net.bias"].clone()
    w[3] = torch.nextafter(w[3], torch.tensor(np.inf))  # one ulp
    b["policy_state"]["action_net.bias"] = w
    assert prov.weights_checksum(b) != base
    assert prov.weights_checksum(dict(a, obs_var=a["obs_var"] * 1.0001)) != base
    assert prov.weights_checksum(dict(a, clip_obs=5.0)) != base


def test_a_file_without_checksum_loads_with_one_warning_and_resaving_adds_it(tmp_path, caplog):
    old = _legacy_file(tmp_path / "old.pt")
    with caplog.at_level(logging.WARNING, logger="karl.control.policy"):
        pol = KarlPolicy.load(old)
    msgs = [r.getMessage() for r in caplog.records]
    assert len(msgs) == 1 and "no weights checksum" in msgs[0] and "\n" not in msgs[0]
    new = resave_policy_file(old, tmp_path / "new.pt")
    data = read_policy_file(new)
    assert data[CHECKSUM_KEY] == prov.weights_checksum(data)
    p = data["meta"]["provenance"]
    assert p["recorded_at"] == "resave" and p["obs_layout"] == 2 and set(p["configs"].values()) == {None}
    x = np.random.default_rng(0).normal(size=(6, 51)).astype(np.float32)
    np.testing.assert_array_equal(KarlPolicy.load(new).act(x), pol.act(x))  # same weights


def test_config_drift_warns_in_one_line_naming_the_files(tmp_path, caplog):
    good = prov.collect_provenance("karl", 2)
    assert good["configs"].keys() == {"curriculum_karl.toml", "env.toml", "robot.toml"}
    save_policy_file(tmp_path / "same.pt", _payload(provenance=good))
    drifted = {**good, "configs": {**good["configs"], "env.toml": "0" * 64},
               "config_values": {**good["config_values"], "env.toml": "0" * 64}}
    save_policy_file(tmp_path / "drift.pt", _payload(provenance=drifted))
    with caplog.at_level(logging.WARNING, logger="karl.control.policy"):
        KarlPolicy.load(tmp_path / "same.pt")
        assert not caplog.records
        KarlPolicy.load(tmp_path / "drift.pt")
    (rec,) = caplog.records
    assert "env.toml" in rec.getMessage() and "robot.toml" not in rec.getMessage() and "\n" not in rec.getMessage()


def test_config_drift_looks_at_values_not_bytes(tmp_path, monkeypatch, caplog):
    """A file whose bytes changed but whose validated values did not (a comment, a key written out at
    its default) is no drift; a changed value is."""
    from karl.config.schema import CONFIG_DIR

    good = prov.collect_provenance("karl", 2)
    env = CONFIG_DIR / "env.toml"
    assert good["config_values"]["env.toml"] == prov.config_values_sha256("env.toml", env)
    cfg_dir = tmp_path / "config"
    cfg_dir.mkdir()
    for f in CONFIG_DIR.glob("*.toml"):
        (cfg_dir / f.name).write_bytes(f.read_bytes())
    text = env.read_text()
    (cfg_dir / "env.toml").write_text("# an edited comment\n" + text.replace('judge = "kinematic"', 'judge = "kinematic"\njudge_world = "arm"'))
    monkeypatch.setattr("karl.config.schema.CONFIG_DIR", cfg_dir)
    assert prov.file_sha256(cfg_dir / "env.toml") != good["configs"]["env.toml"]
    assert prov.config_drift(good) == []  # same values: judge_world's default written out
    assert prov.config_drift({k: v for k, v in good.items() if k != "config_values"}) == ["env.toml"]
    (cfg_dir / "env.toml").write_text(text.replace("close_max_rel_speed = 0.08", "close_max_rel_speed = 0.09"))
    assert prov.config_drift(good) == ["env.toml"]


def test_a_judge_only_key_is_named_as_judge_drift_not_config_drift(tmp_path, monkeypatch, caplog):
    """``[grasp_judge] finger_stall`` came after the shipped policies, which were trained (their physics
    tails) under "push".  At "push" their recorded values still match: no drift of any kind.  At "hold"
    (the default now) the policy runs as trained, so it is no config drift: :func:`judge_drift` names the
    key and its two values, and loading logs that at INFO, not as a warning.  Any other change to the
    same file is still config drift."""
    from karl.assets import policy_path
    from karl.config.schema import CONFIG_DIR
    from karl.control.policy import read_policy_file

    shipped = read_policy_file(policy_path("karl"))["meta"]["provenance"]
    good = prov.collect_provenance("karl", 2)
    cfg_dir = tmp_path / "config"
    cfg_dir.mkdir()
    for f in CONFIG_DIR.glob("*.toml"):
        (cfg_dir / f.name).write_bytes(f.read_bytes())
    text = (CONFIG_DIR / "robot.toml").read_text()
    assert 'finger_stall = "hold"' in text
    monkeypatch.setattr("karl.config.schema.CONFIG_DIR", cfg_dir)
    for m in ("karl", "earl"):
        rec = read_policy_file(policy_path(m))["meta"]["provenance"]
        assert prov.config_drift(rec) == []
        assert prov.judge_drift(rec) == ["robot.toml: grasp_judge.finger_stall = 'push' when trained, 'hold' here"]
    assert prov.config_drift(good) == [] and prov.judge_drift(good) == []  # recorded under "hold"
    with caplog.at_level(logging.INFO, logger="karl.control.policy"):
        KarlPolicy.load(policy_path("karl"))
    assert [r.levelno for r in caplog.records] == [logging.INFO]
    assert "finger_stall" in caplog.records[0].getMessage()

    (cfg_dir / "robot.toml").write_text(text.replace('finger_stall = "hold"', 'finger_stall = "push"'))
    assert prov.config_drift(shipped) == [] and prov.judge_drift(shipped) == []  # the old physics: no drift
    assert prov.config_drift(good) == []
    assert prov.judge_drift(good) == ["robot.toml: grasp_judge.finger_stall = 'hold' when trained, 'push' here"]
    without = "\n".join(line for line in text.splitlines() if not line.startswith("finger_stall"))
    (cfg_dir / "robot.toml").write_text(without)  # the key left out: its default, "hold"
    assert prov.judge_drift(shipped) == ["robot.toml: grasp_judge.finger_stall = 'push' when trained, 'hold' here"]
    (cfg_dir / "robot.toml").write_text(text.replace("hold_time = 1.0", "hold_time = 1.5"))
    assert prov.config_drift(shipped) == ["robot.toml"] and prov.judge_drift(shipped) == []


def test_recorded_config_values_come_from_the_exact_trained_files():
    good = prov.collect_provenance("karl", 2)
    old = {k: v for k, v in good.items() if k != "config_values"}
    assert prov.recorded_config_values(old) == good["config_values"]  # the current files are the trained ones
    unknown = {**old, "configs": {**old["configs"], "env.toml": "0" * 64}, "git_commit": None}
    assert prov.recorded_config_values(unknown)["env.toml"] is None  # bytes nowhere to be found: no claim


def test_huge_weights_are_refused_even_with_a_matching_checksum(tmp_path):
    data = _payload()
    data["policy_state"] = dict(data["policy_state"])
    data["policy_state"]["value_net.weight"] = data["policy_state"]["value_net.weight"] * 1e33
    save_policy_file(tmp_path / "huge.pt", data)
    with pytest.raises(PolicyFileError, match="value_net.weight holds values up to"):
        KarlPolicy.load(tmp_path / "huge.pt")


def _stage(run: Path, k: int, policy: Path) -> None:
    d = run / f"stage{k}"
    d.mkdir(parents=True)
    policy.replace(d / "policy.pt")
    (d / "summary.json").write_text(json.dumps({
        "stage": k, "steps": 100, "wall_s": 1.0, "promoted": True, "success_rate": 0.5, "episodes": 4,
        "outcomes": {"success": 2}, "seed": 0}))


def test_shipping_a_run_from_before_provenance_adds_checksum_and_ship_time_provenance(tmp_path):
    from karl.control.ship import ship_policy

    run = tmp_path / "run"
    _stage(run, 0, _legacy_file(tmp_path / "a.pt"))
    _stage(run, 1, _legacy_file(tmp_path / "b.pt"))
    target = ship_policy(run, "karl", tmp_path / "shipped")
    data = read_policy_file(target)
    p = data["meta"]["provenance"]
    assert p["recorded_at"] == "ship" and p["configs"]["env.toml"] == prov.file_sha256(prov.config_files("karl")["env.toml"])
    record = json.loads((tmp_path / "shipped" / "karl.json").read_text())
    assert record["provenance"] == p and record["weights_sha256"] == data[CHECKSUM_KEY]
    assert record["command"].startswith("karl train --stage 0..1")
    # a run trained with provenance keeps its own record
    trained = prov.collect_provenance("karl", 2)
    run2 = tmp_path / "run2"
    save_policy_file(tmp_path / "c.pt", _payload(provenance=trained))
    _stage(run2, 0, tmp_path / "c.pt")
    assert read_policy_file(ship_policy(run2, "karl", tmp_path / "s2"))["meta"]["provenance"] == trained


# ------------------------------------------------------------------ git state read from files


def _write_index(git: Path, root: Path, paths: list[str]) -> None:
    """A version 2 git index over ``paths`` (written here from the format description, independently of
    the reader in karl.control.provenance)."""
    body = b""
    for p in sorted(paths):
        data = (root / p).read_bytes()
        sha = hashlib.sha1(b"blob %d\0" % len(data) + data).digest()
        name = p.encode()
        entry = struct.pack(">10I", 0, 0, 0, 0, 0, 0, 0o100644, 0, 0, len(data)) + sha
        entry += struct.pack(">H", len(name)) + name
        entry += b"\0" * (8 - len(entry) % 8)
        body += entry
    head = b"DIRC" + struct.pack(">II", 2, len(paths))
    (git / "index").write_bytes(head + body + hashlib.sha1(head + body).digest())


def test_commit_and_dirty_flag_are_read_from_the_git_files(tmp_path):
    root = tmp_path / "repo"
    git = root / ".git"
    (git / "refs" / "heads").mkdir(parents=True)
    (root / "karl").mkdir()
    (root / "karl" / "a.py").write_text("x = 1\n")
    (root / "README.md").write_text("readme with a name long enough to need padding\n")
    (git / "HEAD").write_text("ref: refs/heads/main\n")
    (git / "packed-refs").write_text("# pack-refs\n" + "ab" * 20 + " refs/heads/main\n")
    assert prov.git_commit(root) == "ab" * 20  # from packed-refs
    (git / "refs" / "heads" / "main").write_text("cd" * 20 + "\n")
    assert prov.git_commit(root) == "cd" * 20  # a loose ref wins
    assert prov.git_dirty(root) is None  # no index yet
    _write_index(git, root, ["README.md", "karl/a.py"])
    assert prov.git_dirty(root) is False
    (root / "untracked.txt").write_text("not in the index")
    assert prov.git_dirty(root) is False
    (root / "karl" / "a.py").write_text("x = 2\n")  # same size, other content
    assert prov.git_dirty(root) is True
    assert prov.git_dirty(root, ignore=[root / "karl"]) is False  # a folder left out (a report's own tables)
    assert prov.git_dirty(root, ignore=[tmp_path / "elsewhere"]) is True
    (root / "karl" / "a.py").write_text("x = 1\n")
    (root / "README.md").unlink()
    assert prov.git_dirty(root) is True
    assert prov.git_commit(tmp_path / "not-a-repo") is None and prov.git_dirty(tmp_path / "not-a-repo") is None
    # a linked worktree (`git worktree add`): `.git` is a file naming its own git dir, whose `commondir`
    # leads to the main repository's refs; its index is its own
    wt = tmp_path / "wt"
    wt_git = git / "worktrees" / "wt"
    wt_git.mkdir(parents=True)
    (wt / "karl").mkdir(parents=True)
    (wt / "karl" / "a.py").write_text("x = 1\n")
    (wt / "README.md").write_text("readme with a name long enough to need padding\n")
    (wt / ".git").write_text(f"gitdir: {wt_git}\n")
    (wt_git / "commondir").write_text("../..\n")
    (wt_git / "HEAD").write_text("ref: refs/heads/wip\n")
    assert prov.git_commit(wt) is None  # no such branch yet
    (git / "refs" / "heads" / "wip").write_text("ef" * 20 + "\n")
    assert prov.git_commit(wt) == "ef" * 20
    (git / "refs" / "heads" / "wip").unlink()
    (git / "packed-refs").write_text("# pack-refs\n" + "12" * 20 + " refs/heads/wip\n")
    assert prov.git_commit(wt) == "12" * 20  # the main repository's packed refs
    _write_index(wt_git, wt, ["README.md", "karl/a.py"])
    assert prov.git_dirty(wt) is False


def test_provenance_of_this_checkout():
    p = prov.collect_provenance("karl_no_ekf", 2)
    assert p["recorded_at"] == "train" and p["obs_layout"] == 2 and len(p["obs_terms"]) == 8
    # a variant also depends on its base curriculum
    assert {"curriculum_karl_no_ekf.toml", "curriculum_karl.toml"} <= set(p["configs"])
    assert set(p["libraries"]) >= {"karl", "torch", "stable_baselines3", "mujoco", "numpy", "python"}
    if (Path(prov.__file__).parents[2] / ".git").exists():
        assert len(p["git_commit"]) == 40 and isinstance(p["git_dirty"], bool)
    assert prov.check_provenance(p, 2) is None and "layout 2" in prov.check_provenance(p, 1)


def test_actions_do_not_depend_on_the_callers_torch_thread_count():
    """``act`` runs on one torch thread whatever the caller set, so a deterministic evaluation gives the
    same actions on a 2-core and a 16-core machine (the matrix products split with the thread count)."""
    from karl.control.policy import INFERENCE_THREADS

    pol = KarlPolicy.load(policy_path("karl"))
    obs = np.random.default_rng(3).normal(size=(300, pol.obs_mean.shape[0]))
    before = torch.get_num_threads()
    try:
        acts = []
        for threads in (2, 1, 3):
            torch.set_num_threads(threads)
            acts.append(pol.act(obs))
            assert torch.get_num_threads() == INFERENCE_THREADS == 1
        assert acts[0].shape == (300, 7) and np.abs(acts[0]).max() <= 1.0
        assert np.array_equal(acts[0], acts[1]) and np.array_equal(acts[0], acts[2])
    finally:
        torch.set_num_threads(before)
