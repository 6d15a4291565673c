"""Gymnasium single-env view of the batched simulation (one env, no auto-reset).

Observation: ``Box(-inf, inf, (49,), float32)``, laid out as in
:mod:`karl.task.observation`.  Action: ``Box(-1, 1, (7,), float32)``: six joint speed
commands (scaled by ``robot.toml:arm.command_scale`` to rad/s) and the gripper command
(> 0 closes).  ``terminated`` = success, collision, tracking failure or exhausted grasp
attempts; ``truncated`` = the episode time limit.  ``info`` carries ``outcome``,
``is_success``, ``visible``, ``collision``, ``dist`` (m) and the weighted reward terms.

Registered with gymnasium as ``karl/DynamicGrasp-v0`` (:mod:`karl.envs`): ``gymnasium.make`` calls
:func:`make_dynamic_grasp` with the options a user sets (object, stage, workspace, motion, limit
profile, perception noise, trajectory ...).  ``render_mode="rgb_array"`` renders the overview and the
wrist camera side by side (needs EGL or OSMesa).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from karl.errors import KarlError
from karl.sim.collisions import COLLISION_KINDS
from karl.task.rewards import RewardWeights
from karl.objects.spec import ObjectSpec
from karl.task.env import OUTCOME_NAMES, OUTCOME_SUCCESS, BatchedEnv
from karl.task.config import EnvConfig
from karl.task.vec_env import ACTION_SPACE, observation_space


class KarlEnv(gym.Env):
    """One eye-on-hand episode at a time; see the module docstring for the contract."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self, cfg: EnvConfig | None = None, reward_weights: RewardWeights | None = None, obj: ObjectSpec | None = None,
        render_mode: str | None = None,
    ) -> None:
        super().__init__()
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise KarlError(f"render_mode must be None or 'rgb_array' (got {render_mode!r})")
        self._cfg, self._weights, self._obj = cfg, reward_weights, obj
        self.sim = BatchedEnv(1, cfg, reward_weights, seed=0, obj=obj)
        self.observation_space = observation_space(self.sim.cfg.obs_layout)
        self.action_space = ACTION_SPACE
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": self.sim.cfg.control_hz}
        self._renderer = None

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
            "collision_kind": COLLISION_KINDS[int(s.collision_kind[0])],
            "dist": float(s.dist[0]),
            "phase": int(s.phase[0]),
            "tcp_speed": float(s.tcp_speed[0]),
            "reward_terms": {k: float(v[0]) for k, v in r.terms.items()},
        }
        return r.obs[0].copy(), float(r.reward[0]), bool(r.terminated[0]), bool(r.truncated[0]), info

    def render(self) -> np.ndarray | None:
        """``rgb_array``: overview and wrist camera side by side, (H, W, 3) uint8; None otherwise."""
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            from karl.pipeline.video import SceneRenderer

            self._renderer = SceneRenderer(self.sim.obj, self.sim.cfg.scene)
        s = self.sim
        return self._renderer.frame(s.q[0], s.motion.p_world_obj[0], s.motion.q_world_obj[0], bool(s.closed[0]))

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.sim.close()


def make_dynamic_grasp(
    object: str = "cylinder",  # noqa: A002 - the option's public name
    stage: int = 5,
    *,
    curriculum: str = "karl",
    workspace: str | None = None,
    motion: str | dict[str, float] | None = None,
    limit_profile: str | None = None,
    perception_noise: bool = True,
    trajectory: str | None = None,
    judge: str = "kinematic",
    env_overrides: dict[str, Any] | None = None,
    render_mode: str | None = None,
) -> KarlEnv:
    """The ``karl/DynamicGrasp-v0`` env: stage ``stage`` of curriculum ``curriculum`` (its env settings
    and reward weights) with the user's options on top.

    Args:
        object: one object by registry name or alias (``"coffee cup"``, ``"mug"``, a primitive); sets
            (``train`` …) need the batched :class:`~karl.task.vec_env.KarlVecEnv`.
        stage: curriculum stage (0 … 5 for KARL): start pose, motions, time limit, loss events, reward.
        curriculum: ``karl`` or ``earl`` (or an ablation variant).
        workspace: object workspace (``W_EARL``, ``W_A``, ``W_B``, ``W_KARL``); default: the stage's.
        motion: a motion pattern name (``motions.toml``: ``linear``, ``arc``, ``bspline`` …) or
            ``{name: probability}``; default: the stage's mix.
        limit_profile: arm limits (``cell_safe``, ``ur5e_rated``); default: the stage's.
        perception_noise: the oracle's calibrated camera-frame pose noise (False: exact poses).
        trajectory: a trajectory CSV the object follows instead of ``motion`` (:mod:`karl.sim.trajectory_file`).
        judge: grasp judge, ``kinematic`` (training's, fast) or ``physics``.
        env_overrides: any other :class:`~karl.task.config.EnvConfig` keys (validated).
        render_mode: None or ``"rgb_array"``.
    """
    from karl.control.curriculum import load_curriculum
    from karl.task.multi import object_names

    st = load_curriculum(curriculum).stage(int(stage))
    over: dict[str, Any] = {"object": object, "oracle_noise": bool(perception_noise), "judge": judge}
    if workspace is not None:
        over["workspace"] = workspace
    if motion is not None:
        over["motions"] = {motion: 1.0} if isinstance(motion, str) else dict(motion)
    if limit_profile is not None:
        over["limit_profile"] = limit_profile
    if trajectory is not None:
        over["trajectory"] = str(trajectory)
    cfg = st.env_config().replace(**over, **(env_overrides or {}))
    names = object_names(cfg)
    if len(names) != 1:
        raise KarlError(f"object {object!r} names {len(names)} objects; a gymnasium env runs one (use "
                        f"karl.task.vec_env.KarlVecEnv for a set)")
    return KarlEnv(cfg.replace(object=names[0]), st.reward, render_mode=render_mode)
