"""`gymnasium.make("karl/DynamicGrasp-v0", ...)`: registration, options, both checkers, a plain SB3 script."""

import runpy
import sys
from importlib.metadata import entry_points

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import karl  # noqa: F401  (registers the env)
from karl.envs import ENV_ID
from karl.errors import KarlError, UnknownNameError
from karl.sim.motion_families import TRAJECTORY


def test_registered_on_import_and_declared_as_a_plugin():
    assert ENV_ID in gym.registry
    assert any(ep.value == "karl.envs:register_envs" for ep in entry_points(group="gymnasium.envs"))


def test_made_env_passes_both_checkers_with_the_options():
    env = gym.make(ENV_ID, object="coffee cup", stage=5)
    try:
        sim = env.unwrapped.sim
        assert sim.obj.name == "coffee cup" and sim.cfg.control_hz == 20.0 and sim.cfg.blackout_prob > 0
        check_env(env.unwrapped, skip_render_check=True)
        sb3_check_env(env)
    finally:
        env.close()


def test_options_reach_the_env(tmp_path):
    csv = tmp_path / "t.csv"
    csv.write_text("t,x,y,z,qw,qx,qy,qz\n0,0.55,-0.1,0.07,1,0,0,0\n4,0.55,0.1,0.07,1,0,0,0\n")
    env = gym.make("karl:karl/DynamicGrasp-v0", object="mug", stage=0, workspace="W_KARL", motion="arc",
                   limit_profile="ur5e_rated", perception_noise=False, env_overrides={"episode_time": 5.0})
    try:
        cfg = env.unwrapped.sim.cfg
        assert (cfg.object, cfg.workspace, cfg.motions, cfg.limit_profile, cfg.oracle_noise, cfg.episode_time) == (
            "coffee cup", "W_KARL", {"arc": 1.0}, "ur5e_rated", False, 5.0)
        obs, _ = env.reset(seed=3)
        obs2, _ = env.reset(seed=3)
        assert np.array_equal(obs, obs2)
        _, _, term, trunc, info = env.step(env.action_space.sample())
        assert {"outcome", "is_success", "reward_terms"} <= set(info)
    finally:
        env.close()
    env = gym.make(ENV_ID, object="soda can", motion={"sinusoid": 0.5, "conveyor": 0.5}, trajectory=str(csv))
    try:
        assert env.unwrapped.sim.motion.family[0] == TRAJECTORY  # the file wins over the motions
    finally:
        env.close()
    env = gym.make(ENV_ID, object="soda can", render_mode="rgb_array")
    try:
        env.reset(seed=0)
        frame = env.render()
        assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8 and frame.std() > 0
    finally:
        env.close()
    with pytest.raises(KarlError, match="a gymnasium env runs one"):
        gym.make(ENV_ID, object="heldout")
    with pytest.raises(UnknownNameError, match="workspace"):
        gym.make(ENV_ID, workspace="W_Z")


@pytest.mark.slow
def test_the_plain_sb3_example_trains(monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["train_gymnasium_sb3.py", "--steps", "64", "--object", "soda can"])
    runpy.run_path("examples/train_gymnasium_sb3.py", run_name="__main__")
    assert "trained 64 steps" in capsys.readouterr().out
