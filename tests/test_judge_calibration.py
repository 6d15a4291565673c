"""The judge calibration bench (``python -m karl.bench.judge_calibration``) on real closures: it collects them
from a real physics-judged env, replays the contact rule on the recorded poses, and reproduces the env's own
online verdicts (the same rule, the same thresholds).  Also the symmetry helper, per env."""

import numpy as np
import pytest


def test_symmetric_true_pose_per_env():
    from karl.bench.judge_calibration import symmetric_true_pose
    from karl.geometry.rotations import quat_to_mat, rpy_to_quat

    def T_of(rpy):
        T = np.eye(4)
        T[:3, :3] = quat_to_mat(rpy_to_quat(rpy))
        return T

    T_true = np.stack([T_of([0.0, 0.0, 0.3])] * 3)
    T_est = np.stack([T_of([0.0, 0.0, 1.1])] * 3)
    out = symmetric_true_pose(T_true, T_est, np.array([0, 1, 2]))
    np.testing.assert_allclose(out[0], T_true[0])  # no symmetry: the true pose
    np.testing.assert_allclose(out[1][:3, :3], T_est[1][:3, :3], atol=1e-12)  # about z: turned onto the estimate
    np.testing.assert_allclose(out[2][:3, :3], T_est[2][:3, :3])  # any orientation: the estimate's
    np.testing.assert_allclose(symmetric_true_pose(T_true, T_est, 1), out[1:2].repeat(3, 0), atol=1e-12)


@pytest.mark.parametrize("controller", ["pbvs"])
def test_collected_closures_replay_the_env_verdicts(controller):
    from karl.bench.judge_calibration import build_dataset, contact_features, contact_verdicts
    from karl.task.config import load_env_config
    from karl.task.grasp_event import ContactThresholds

    cs = build_dataset([controller], ("soda can", "cereal box"), episodes=4, seed=3, n_envs=4)
    assert len(cs) >= 4, len(cs)  # PBVS closes at least once per episode
    assert set(cs.object) == {"soda can", "cereal box"}
    feat = contact_features(cs)
    replay = contact_verdicts(feat, ContactThresholds.of(load_env_config()))
    agree = np.mean(np.asarray(replay) == np.asarray(cs.kin_env))
    assert agree == 1.0, (agree, replay, cs.kin_env)  # the replay is the online rule, step for step
    assert np.mean(cs.phys_ok) > 0.5  # PBVS's closures mostly hold in physics
