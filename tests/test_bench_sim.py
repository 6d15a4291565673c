"""`karl bench sim`'s machinery (not its timings: those are figures, not tests)."""

import numpy as np

from karl.bench.sim import ZeroCostVecEnv, bench_raw, record_stream


def test_replay_baseline_returns_karls_recorded_stream_step_for_step():
    rec = record_stream(16, 12, seed=3)
    assert rec["obs"].shape == (12, 16, 49) and rec["dones"].any()  # episodes end inside the recording
    env = ZeroCostVecEnv(16, recording=rec)
    assert np.array_equal(env.reset(), rec["reset_obs"])
    for k in range(14):  # wraps around after the recording
        obs, rew, done, infos = env.step(np.zeros((16, 7), np.float32))
        j = k % 12
        assert np.array_equal(obs, rec["obs"][j]) and np.array_equal(rew, rec["rewards"][j])
        assert np.array_equal(done, rec["dones"][j])
        for i in np.flatnonzero(done):
            assert "terminal_observation" in infos[i] and "TimeLimit.truncated" in infos[i]


def test_zero_observation_baseline_truncates_fixed_length_episodes():
    env = ZeroCostVecEnv(4, episode_len=3)
    env.reset()
    dones = [env.step(np.zeros((4, 7), np.float32))[2] for _ in range(3)]
    assert not dones[0].any() and not dones[1].any() and dones[2].all()


def test_raw_throughput_run_reports_its_figures():
    r = bench_raw(num_envs=40, steps=3, worker=True)
    assert r["collision_worker"] and r["env_steps_per_s"] > 0 and r["rss_mib_worker"] > 0
