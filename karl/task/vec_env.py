"""Stable-baselines3 ``VecEnv`` over :class:`~karl.task.env.BatchedEnv`.

SB3 contract (``stable_baselines3/common/vec_env/base_vec_env.py``):

* ``reset()`` returns observations only; per-env reset infos go to ``reset_infos``;
  ``seed()`` applies at the next reset.
* ``step_wait()`` returns ``(obs, rewards, dones, infos)`` with ``done = terminated or
  truncated``; finished envs are reset at once, their last observation is in
  ``infos[i]["terminal_observation"]`` and ``infos[i]["TimeLimit.truncated"]`` is True
  exactly when the episode ended by the time limit (PPO then bootstraps the value).
* Finished episodes also carry ``infos[i]["episode"] = {"r", "l", "t"}`` (as SB3's Monitor
  writes it) plus ``outcome``, ``is_success`` and ``time_to_grasp`` (s).

Per-step per-env data beyond that lives in arrays on ``env.sim`` (``visible``,
``collision``, ``dist``, ``outcome`` ...), not in dicts.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices

from karl.sim.collisions import COLLISION_KINDS
from karl.task.observation import OBS_BOUND, OBS_LAYOUT, obs_dim
from karl.task.rewards import TERM_NAMES, RewardWeights
from karl.objects.spec import ObjectSpec
from karl.task.env import OUTCOME_NAMES, OUTCOME_SUCCESS
from karl.task.grasp_event import PHASE_NAMES
from karl.task.config import EnvConfig

def observation_space(layout: int = OBS_LAYOUT) -> spaces.Box:
    """The observation space of layout ``layout`` (:mod:`karl.task.observation`)."""
    return spaces.Box(-OBS_BOUND, OBS_BOUND, (obs_dim(layout),), np.float32)


OBSERVATION_SPACE = observation_space()
ACTION_SPACE = spaces.Box(-1.0, 1.0, (7,), np.float32)


class KarlVecEnv(VecEnv):
    """N eye-on-hand envs in one process, stepping in lock-step with auto-reset."""

    def __init__(
        self,
        num_envs: int,
        cfg: EnvConfig | None = None,
        reward_weights: RewardWeights | None = None,
        seed: int | None = 0,
        obj: ObjectSpec | None = None,
    ) -> None:
        from karl.task.multi import make_env

        self.sim = make_env(num_envs, cfg, reward_weights, seed=seed, obj=obj)
        self.render_mode = None
        super().__init__(self.sim.n, observation_space(self.sim.cfg.obs_layout), ACTION_SPACE)
        self._actions: np.ndarray | None = None
        self._ep_return = np.zeros(self.num_envs)
        self._ep_len = np.zeros(self.num_envs, int)
        self._pending_seed: int | None = None

    # -- VecEnv API ---------------------------------------------------------------
    def reset(self) -> np.ndarray:
        if self._pending_seed is not None:
            self.sim.seed(self._pending_seed)
            self._pending_seed = None
        obs = self.sim.reset(np.arange(self.num_envs)).copy()
        self._ep_return[:] = 0
        self._ep_len[:] = 0
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions).reshape(self.num_envs, -1)

    def step_wait(self):
        assert self._actions is not None, "step_async must be called before step_wait"
        r = self.sim.step(self._actions)
        self._actions = None
        self._ep_return += r.reward
        self._ep_len += 1
        dones = r.terminated | r.truncated
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        obs = r.obs
        done_idx = np.flatnonzero(dones)
        if done_idx.size:
            sim = self.sim
            term_obs = obs[done_idx].copy()
            # per-episode numbers as Python scalars in one conversion each (not per env and key)
            trunc = (r.truncated[done_idx] & ~r.terminated[done_idx]).tolist()
            ret, length = self._ep_return[done_idx].tolist(), self._ep_len[done_idx].tolist()
            outcome, ttg = sim.outcome[done_idx].tolist(), sim.time_to_grasp[done_idx].tolist()
            lost = sim.ever_lost[done_idx].tolist()
            peak = sim.peak_tcp_speed[done_idx].tolist()
            premature = sim.premature[done_idx].tolist()
            closures = sim.closures[done_idx].tolist()
            touched = sim.collision_kind[done_idx].tolist()
            hit_in = sim.collision_phase[done_idx].tolist()
            terms = sim.episode_term_sums[:, done_idx].T.tolist()
            for k, i in enumerate(done_idx.tolist()):
                infos[i] = {
                    "terminal_observation": term_obs[k],
                    "TimeLimit.truncated": trunc[k],
                    "episode": {"r": ret[k], "l": length[k], "t": 0.0},
                    "outcome": OUTCOME_NAMES[outcome[k]],
                    "is_success": outcome[k] == OUTCOME_SUCCESS,
                    "time_to_grasp": ttg[k],
                    "ever_lost": lost[k],
                    "peak_tcp_speed": peak[k],
                    "premature_grasps": premature[k],
                    "closures": closures[k],
                    "collision_kind": COLLISION_KINDS[touched[k]],
                    "collision_phase": PHASE_NAMES[hit_in[k]] if hit_in[k] >= 0 else None,
                    "reward_terms": dict(zip(TERM_NAMES, terms[k])),
                }
            self._ep_return[done_idx] = 0
            self._ep_len[done_idx] = 0
            obs = sim.reset(done_idx)
        return obs.copy(), r.reward.copy(), dones, infos

    def close(self) -> None:
        self.sim.close()

    def seed(self, seed: int | None = None) -> Sequence[None | int]:
        self._pending_seed = seed
        return [seed] * self.num_envs

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [getattr(self, attr_name)] * len(self._get_indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        out = getattr(self, method_name)(*method_args, **method_kwargs)
        return [out] * len(self._get_indices(indices))

    def env_is_wrapped(self, wrapper_class, indices: VecEnvIndices = None) -> list[bool]:
        return [False] * len(self._get_indices(indices))

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [None] * self.num_envs
