"""Gymnasium single-env view of the batched simulation (one env, no auto-reset).

Observation: ``Box(-inf, inf, (49,), float32)``, laid out as in
:mod:`karl.task.observation`.  Action: ``Box(-1, 1, (7,), float32)``: six joint speed
commands (scaled by ``robot.toml:arm.command_scale`` to rad/s) and the gripper command
(> 0 closes).  ``terminated`` = success, collision, tracking failure or exhausted grasp
attempts; ``truncated`` = the episode time limit.  ``info`` carries ``outcome``,
``is_success``, ``visible``, ``collision``, ``dist`` (m) and the weighted reward terms.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from karl.task.rewards import RewardWeights
from karl.objects.spec import ObjectSpec
from karl.task.env import OUTCOME_NAMES, OUTCOME_SUCCESS, BatchedEnv
from karl.task.config import EnvConfig
from karl.task.vec_env import ACTION_SPACE, observation_space


class KarlEnv(gym.Env):
    """One eye-on-hand episode at a time; see the module docstring for the contract."""

    metadata = {"render_modes": []}

    def __init__(
        self, cfg: EnvConfig | None = None, reward_weights: RewardWeights | None = None, obj: ObjectSpec | None = None
    ) -> None:
        super().__init__()
        self._cfg, self._weights, self._obj = cfg, reward_weights, obj
        self.sim = BatchedEnv(1, cfg, reward_weights, seed=0, obj=obj)
        self.observation_space = observation_space(self.sim.cfg.obs_layout)
        self.action_space = ACTION_SPACE

    @property
    def dt(self) -> float:
        return self.sim.cfg.dt

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        if seed is not None:
            self.sim.seed(seed)
        obs = self.sim.reset(np.arange(1))
        return obs[0].copy(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = np.asarray(action, dtype=np.float64).reshape(1, 7)
        r = self.sim.step(a)
        s = self.sim
        info = {
            "outcome": OUTCOME_NAMES[int(s.outcome[0])],
            "is_success": bool(s.outcome[0] == OUTCOME_SUCCESS),
            "visible": bool(s.visible[0]),
            "collision": bool(s.collision[0]),
            "dist": float(s.dist[0]),
            "phase": int(s.phase[0]),
            "tcp_speed": float(s.tcp_speed[0]),
            "reward_terms": {k: float(v[0]) for k, v in r.terms.items()},
        }
        return r.obs[0].copy(), float(r.reward[0]), bool(r.terminated[0]), bool(r.truncated[0]), info
