"""`karl export POLICY --onnx`: the exported graph acts like the torch policy, carries its metadata,
and runs without torch or SB3."""

import json
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from karl.assets import policy_path
from karl.control.onnx_export import METADATA_FORMAT, export_onnx
from karl.control.onnx_policy import OnnxPolicy, OnnxPolicyError
from karl.control.policy import KarlPolicy
from karl_cli.main import app


def _recorded_observations(pol: KarlPolicy, n_envs: int = 50, steps: int = 20) -> np.ndarray:
    """(n_envs · steps, obs_dim) observations of the policy acting on its training stage's distribution."""
    from karl.control.curriculum import load_curriculum
    from karl.eval.stage_eval import method_settings
    from karl.task.env import BatchedEnv

    stage = load_curriculum(pol.meta["curriculum"]).stage(int(pol.meta["stage"]))
    cfg = method_settings(stage.env_config().replace(object="soda can"), pol.meta, pol.obs_layout)
    env = BatchedEnv(n_envs, cfg, stage.reward, seed=4)
    out = []
    try:
        obs = env._obs.copy()
        for _ in range(steps):
            out.append(obs)
            r = env.step(pol.act(obs))
            done = np.flatnonzero(r.terminated | r.truncated)
            obs = (env.reset(done) if done.size else r.obs).copy()
    finally:
        env.close()
    return np.concatenate(out).astype(np.float32)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("onnx") / "karl.onnx"
    return export_onnx(policy_path("karl"), out), out


def test_onnxruntime_matches_torch_on_1000_recorded_observations(exported):
    summary, out = exported
    pol = KarlPolicy.load(policy_path("karl"))
    obs = _recorded_observations(pol)
    assert obs.shape == (1000, pol.obs_mean.shape[0]) and np.isfinite(obs).all()
    onnx_pol = OnnxPolicy.load(out)
    diff = np.abs(onnx_pol.act(obs) - pol.act(obs)).max()
    assert diff <= 1e-5, diff
    # outside the normalisation statistics too (clipped z), and one observation at a time
    wild = (pol.obs_mean + 30 * np.sqrt(pol.obs_var) * np.random.default_rng(1).standard_normal((64, obs.shape[1])))
    wild = wild.astype(np.float32)
    assert np.abs(onnx_pol.act(wild) - pol.act(wild)).max() <= 1e-5
    assert np.abs(onnx_pol.act(obs[0]) - pol.act(obs[:1])).max() <= 1e-5
    assert summary["checked"] and summary["max_abs_diff"] <= 1e-5


def test_the_file_carries_its_metadata(exported):
    summary, out = exported
    meta = OnnxPolicy.load(out).metadata
    assert meta["karl.format"] == METADATA_FORMAT and meta["karl.source_policy"] == "karl.pt"
    # the shipped KARL policy reads observation layout 2 (51 values: layout 1's 49 + EKF radius + time lost)
    assert meta["karl.obs_dim"] == "51" and meta["karl.obs_layout"] == "2" and meta["karl.act_dim"] == "7"
    assert sum(w for _, w in json.loads(meta["karl.obs_terms"])) == 51
    assert json.loads(meta["karl.control_hz"]) == 20.0 and len(json.loads(meta["karl.joint_speed_rad_s"])) == 6
    assert json.loads(meta["karl.policy_meta"])["curriculum"] == "karl"
    assert len(meta["karl.weights_sha256"]) == 64 and summary["metadata"] == meta


def test_running_the_export_needs_neither_torch_nor_sb3(exported):
    _, out = exported
    code = ("import sys, numpy as np\n"
            "from karl.control.onnx_policy import OnnxPolicy\n"
            f"a = OnnxPolicy.load({str(out)!r}).act(np.zeros((3, 51), np.float32))\n"
            "assert a.shape == (3, 7) and np.abs(a).max() <= 1\n"
            "print(sorted(m for m in ('torch', 'stable_baselines3', 'mujoco') if m in sys.modules))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


def test_cli_export_and_its_errors(tmp_path):
    runner = CliRunner()
    out = tmp_path / "deploy" / "earl.onnx"
    r = runner.invoke(app, ["export", "earl", "--onnx", str(out), "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.stdout)
    assert out.is_file() and res["act_dim"] == 7 and res["max_abs_diff"] <= 1e-5
    r = runner.invoke(app, ["export", str(tmp_path / "missing.pt"), "--onnx", str(tmp_path / "x.onnx")])
    assert r.exit_code == 1 and "not found" in r.output
    r = runner.invoke(app, ["export", "earl", "--onnx", str(tmp_path)])
    assert r.exit_code == 1 and "directory" in r.output
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(OnnxPolicyError, match="not a readable ONNX model"):
        OnnxPolicy.load(tmp_path / "junk.onnx")
