"""A few-thousand-step training smoke run, resume, policy files, and the shipped policies."""

import json
import os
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
    # the loaded policy computes what the saved tensors say: an independent forward pass (normalise, three
    # ELU layers, the action head, clip) on observations spread wide enough that some actions saturate
    data = read_policy_file(out / "stage0" / "policy.pt")
    st = {k: v.double().numpy() for k, v in data["policy_state"].items()}
    obs = np.random.default_rng(1).normal(0, 3, (64, 51)).astype(np.float32)
    mean, var = data["obs_mean"].double().numpy(), data["obs_var"].double().numpy()
    h = np.clip((obs - mean) / np.sqrt(var + data["epsilon"]), -data["clip_obs"], data["clip_obs"])
    for k in (0, 2, 4):
        z = h @ st[f"mlp_extractor.policy_net.{k}.weight"].T + st[f"mlp_extractor.policy_net.{k}.bias"]
        h = np.where(z > 0, z, np.expm1(z))  # ELU
    ref = np.clip(h @ st["action_net.weight"].T + st["action_net.bias"], -1, 1)
    np.testing.assert_allclose(pol.act(obs), ref, atol=1e-5)


def test_policies_record_their_provenance_and_checksum(tiny_run):
    from karl.control.provenance import config_files, file_sha256, weights_checksum

    _, out, _ = tiny_run
    for name in ("policy.pt", "checkpoint.pt"):
        data = read_policy_file(out / "stage0" / name)
        assert data["weights_sha256"] == weights_checksum(data)
        p = data["meta"]["provenance"]
        assert p["recorded_at"] == "train" and p["obs_layout"] == 2
        assert p["configs"] == {n: file_sha256(f) for n, f in config_files("karl").items()}
        assert p["libraries"]["torch"] == torch.__version__
        umask = os.umask(0)
        os.umask(umask)
        assert (out / "stage0" / name).stat().st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's 0600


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
    for bad in ("6", "x", "0..9"):
        with pytest.raises(KarlError):
            parse_stage_range(bad, 6)
    with pytest.raises(KarlError, match="reversed"):
        parse_stage_range("2..1", 6)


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


def test_stage_tails_train_in_order_after_their_stage_and_ship_as_the_final_policy(tmp_path: Path):
    """A stage with two tails: each trains next from the part before it with its own overrides of the
    stage's settings, the last one's policy is the run's final one, the shipped record lists them after
    their stage, and resuming retrains nothing."""
    import dataclasses

    from karl.control.curriculum import TailConfig
    from karl.control.ship import part_label, ship_policy
    from karl.control.train import final_policy

    cur = load_curriculum("karl")
    st0 = dataclasses.replace(cur.stages[0], tails=(TailConfig(1024, {"episode_time": 10.0}, {"move": 1.0}),
                                                    TailConfig(512, {}, {"collision": 7.0})))
    cur = dataclasses.replace(cur, stages=(st0,))
    assert st0.total_steps == st0.steps + 1536
    tail = st0.tail_stage()
    assert tail.reward.move == 1.0 and tail.reward.grasp == st0.reward.grasp
    assert tail.env_config().episode_time == 10.0 and tail.env_config().workspace == st0.env_config().workspace
    second = st0.tail_stage(2)  # overrides the stage's settings, not the first tail's
    assert second.reward.collision == 7.0 and second.reward.move == st0.reward.move
    assert second.env_config().episode_time == st0.env_config().episode_time
    with pytest.raises(KarlError, match="has 2 tail"):
        st0.tail_stage(3)
    out = tmp_path / "run"
    assert final_policy(out, 0) == out / "stage0" / "policy.pt"  # no tail yet
    res = train_stages(cur, [0], out, steps=1024, n_envs=16, seed=0, tensorboard=False)
    assert [r.get("tail", 0) for r in res] == [0, 1, 2]
    assert res[1]["init_policy"].endswith("stage0/policy.pt") and res[2]["init_policy"].endswith("stage0/tail/policy.pt")
    assert second.steps == 512 and all(r["steps"] == 1024 for r in res)  # --steps sets every part's budget
    assert final_policy(out, 0) == out / "stage0" / "tail2" / "policy.pt"
    shipped = ship_policy(out, "karl", tmp_path / "ship")
    rec = json.loads((tmp_path / "ship" / "karl.json").read_text())
    assert [part_label(s) for s in rec["stages"]] == ["0", "0 (tail)", "0 (tail 2)"]
    assert rec["total_steps"] == sum(r["steps"] for r in res)
    assert read_policy_file(shipped)["weights_sha256"] == read_policy_file(final_policy(out, 0))["weights_sha256"]
    again = train_stages(cur, [0], out, steps=1024, n_envs=16, seed=0, resume=True, tensorboard=False)
    assert [r["steps"] for r in again] == [r["steps"] for r in res]  # finished: nothing retrained


def test_stage_tail_tables_are_validated(tmp_path: Path):

    src = (Path(__file__).resolve().parents[1] / "karl/config/curriculum_earl.toml").read_text()
    src = src[:src.index("\ntail = [")] + "\n"  # without the shipped tails
    good = tmp_path / "good.toml"
    good.write_text(src + 'tail = { steps = 1000, env = { judge = "physics" }, reward = { collision = 9.0 } }\n')
    last = load_curriculum(path=good).stages[-1]
    assert [t.steps for t in last.tails] == [1000] and last.tail_stage().env_config().judge == "physics"
    assert last.tail_stage().reward.collision == 9.0 and last.tail_stage().promote_success > 1
    good.write_text(src + 'tail = [{ steps = 10 }, { steps = 20, env = { judge = "physics" } }]\n')
    last = load_curriculum(path=good).stages[-1]
    assert [t.steps for t in last.tails] == [10, 20] and last.tail_stage(2).env_config().judge == "physics"
    for tail, msg in (("{ steps = 0 }", "steps must be"), ("{ steps = 10, rewards = {} }", "unknown keys"),
                      ("{ steps = 10, reward = { speed = 1.0 } }", "unknown terms"),
                      ('{ steps = 10, env = { judge = "oracle" } }', "oracle"), ("[]", "empty array"),
                      ("[{ steps = 10 }, { steps = -1 }]", r"tail\[1\]\.steps must be"), ("3", "must be a table")):
        bad = tmp_path / "bad.toml"
        bad.write_text(src + f"tail = {tail}\n")
        with pytest.raises(KarlError, match=msg):
            load_curriculum(path=bad)


def test_shipped_readme_names_each_parts_training_judge():
    """The policies README says which judge each part trained with: KARL's final stage is kinematic, its
    collision tail too, its last tail physics; a part this checkout's curricula do not have reads "?"."""
    from karl.control.ship import _training_judge

    assert [_training_judge("karl", {"stage": 5, "tail": t}) for t in (0, 1, 2)] == ["kinematic", "kinematic", "physics"]
    assert _training_judge("earl", {"stage": 2, "tail": 2}) == "physics"
    assert _training_judge("karl", {"stage": 0, "tail": 3}) == "?" and _training_judge("karl", {"stage": 9}) == "?"


def test_archived_runs_keep_every_summary_and_only_the_final_policy(tmp_path: Path):
    """scripts/archive_runs.sh: the archive holds each part's summary and wall time and the run's final policy
    alone, and ``final_policy`` names that file in the archive as it does in the run; an unfinished run is
    skipped."""
    import subprocess

    from karl.control.train import final_policy

    src = tmp_path / "src"
    parts = [f"stage{k}" for k in range(6)] + ["stage5/tail", "stage5/tail2"]
    for run, n in (("karl_s0", len(parts)), ("karl_s1", 3)):  # karl_s1 stopped in stage 2
        for i, part in enumerate(parts[:n]):
            d = src / run / part
            d.mkdir(parents=True)
            (d / "policy.pt").write_bytes(f"{run} {part}".encode())
            (d / "summary.json").write_text(json.dumps({"part": i}))
            (d / "wall.json").write_text("{}")
            (d / "checkpoint.pt").write_bytes(b"big")
    root = Path(__file__).resolve().parents[1]
    r = subprocess.run(["bash", str(root / "scripts" / "archive_runs.sh"), str(src), str(tmp_path / "arch")],
                       capture_output=True, text=True, cwd=root)
    assert r.returncode == 0, r.stderr
    arch = tmp_path / "arch" / "karl_s0"
    assert sorted(p.relative_to(arch).as_posix() for p in arch.rglob("policy.pt")) == ["stage5/tail2/policy.pt"]
    assert len(list(arch.rglob("summary.json"))) == len(parts) == len(list(arch.rglob("wall.json")))
    assert not list(arch.rglob("checkpoint.pt"))
    assert final_policy(arch, 5) == arch / "stage5" / "tail2" / "policy.pt"
    assert final_policy(arch, 5).read_bytes() == final_policy(src / "karl_s0", 5).read_bytes()
    assert not (tmp_path / "arch" / "karl_s1").exists() and "karl_s1 has not finished" in r.stderr
