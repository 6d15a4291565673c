"""`karl bench sim`'s machinery (not its timings: those are figures, not tests)."""

import numpy as np
import pytest

from karl.bench.sim import MachineProbe, ZeroCostVecEnv, bench_raw, record_stream, spread, training_setup
from karl.task.config import load_env_config
from karl.task.observation import obs_dim


def test_replay_baseline_returns_karls_recorded_stream_step_for_step():
    rec = record_stream(16, 12, seed=3, cfg=load_env_config().replace(episode_time=0.8))  # 8-step episodes
    # episodes end inside the recording
    assert rec["obs"].shape == (12, 16, obs_dim(rec["layout"])) and rec["dones"].any()
    env = ZeroCostVecEnv(16, recording=rec)
    assert env.observation_space.shape == (obs_dim(rec["layout"]),)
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


def test_raw_throughput_run_reports_its_figures_and_their_spread():
    r = bench_raw(num_envs=40, steps=3, worker=True, repeats=2)
    assert r["collision_worker"] and r["rss_mib_worker"] > 0
    s = r["env_steps_per_s_spread"]
    assert r["repeats"] == len(r["windows"]) == 2
    assert s["min"] <= s["median"] == r["env_steps_per_s"] <= s["max"]
    assert r["step_ms_percentiles"]["p50"] <= r["step_ms_percentiles"]["max"]
    for w in r["windows"]:
        # env-steps/s and ms per batch step are two views of one timing: 40 env-steps per batch step
        assert w["env_steps_per_s"] * w["ms_per_batch_step"] / 1e3 == pytest.approx(40)
        assert w["compiled_kernels"] >= 0 and w["other_processes_cores"] >= 0


def test_throughput_of_a_step_of_known_duration():
    """A batch step that takes 20 ms: 8 envs → at most 400 env-steps/s (sleep only overshoots), and the
    per-step percentiles see every step (so a throughput that counted wrongly, or timed something else,
    fails here)."""
    import time

    from karl.bench.sim import RawRun

    run = RawRun(8, 4, seed=0, worker=False)
    try:
        run.env.step = lambda a: time.sleep(0.02)
        for _ in range(2):
            run.window()
        r = run.summary()
    finally:
        run.close()
    assert 200 <= r["env_steps_per_s"] <= 400
    assert 20.0 <= r["ms_per_batch_step"] <= 40.0
    assert r["step_ms_percentiles"]["p50"] >= 20.0 and len(run.step_ms) == 8
    assert r["env_steps_per_s"] == pytest.approx(8e3 / r["ms_per_batch_step"], rel=0.15)  # loose: a loaded host adds time between steps


def test_spread_and_machine_probe():
    assert spread([3.0, 1.0, 2.0]) == {"median": 2.0, "min": 1.0, "max": 3.0}
    with MachineProbe() as p:
        sum(i * i for i in range(200_000))
    d = p.as_dict()
    assert set(d) == {"load1_at_start", "other_processes_cores", "steal_cores"} and d["other_processes_cores"] >= 0


def test_ppo_ratio_runs_at_the_final_stages_training_setup():
    from karl.control.curriculum import load_curriculum

    cfg, reward, ppo, stage = training_setup()
    final = load_curriculum("karl").stages[-1]
    assert stage == final.index and reward == final.reward and ppo.n_envs == 256
    assert cfg.judge == "kinematic" and cfg.collision_worker
    assert cfg.control_hz == final.env_config().control_hz and cfg.workspace == final.env_config().workspace
    with pytest.raises(Exception):
        training_setup(stage=99)
    # the final stage's physics-judged tail, with its own judge and weights
    cfg2, reward2, _, stage2 = training_setup(tail=2)
    assert stage2 == final.index and cfg2.judge == "physics" and cfg2.collision_worker
    assert reward2 == final.tail_stage(2).reward and reward2.collision == 60.0


def test_final_stage_ratio_adds_up_wall_time_per_part():
    """4 M steps at ratio 0.5 and 1 M steps at ratio 0.25 (same replay speed): karl's time is
    4/0.5 + 1/0.25 = 12 units against the replay's 5, so the stage's ratio is 5/12."""
    from karl.bench.sim import final_stage_as_trained

    def part(karl: float, judge: str) -> dict:
        return {"karl_steps_per_s": karl, "replay_steps_per_s": 1000.0, "ratio": karl / 1000.0,
                "setup": {"judge": judge}}

    res = final_stage_as_trained([(4_000_000, part(500.0, "kinematic")), (1_000_000, part(250.0, "physics"))])
    assert res["ratio"] == pytest.approx(5 / 12) and res["env_steps"] == 5_000_000
    assert [p["judge"] for p in res["parts"]] == ["kinematic", "physics"]
