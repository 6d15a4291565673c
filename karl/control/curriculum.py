"""Curricula as data: ``config/curriculum_<name>.toml`` → validated :class:`Curriculum`.

A stage is a set of env overrides (on top of ``config/env.toml``), the eight reward
weights, a step budget and a promotion rule ("advance when the rolling success rate over
the last ``window`` episodes reaches ``promote_success``, after ``min_steps``").
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from karl.config import builtin_path, check_version, from_dict, read_toml
from karl.task.rewards import RewardWeights
from karl.errors import ConfigError, UnknownNameError
from karl.task.config import EnvConfig, load_env_config

#: Built-in curricula (``config/curriculum_<name>.toml``): KARL, EARL, and the two ablation
#: variants of experiment E (KARL's stages without the EKF, EARL's stages with it).
CURRICULA = ("karl", "earl", "karl_no_ekf", "earl_ekf")


@dataclass(frozen=True)
class PPOConfig:
    """PPO hyper-parameters (SB3 names; sizes in env steps)."""

    n_envs: int
    n_steps: int
    batch_size: int
    n_epochs: int
    learning_rate: float
    gamma: float
    gae_lambda: float
    clip_range: float
    ent_coef: float
    vf_coef: float
    max_grad_norm: float
    net_arch: tuple[int, ...]
    log_std_init: float = 0.0

    def validate(self) -> None:
        if min(self.n_envs, self.n_steps, self.batch_size, self.n_epochs) < 1:
            raise ConfigError("ppo n_envs, n_steps, batch_size, n_epochs must be ≥ 1")


@dataclass(frozen=True)
class StageConfig:
    index: int
    steps: int
    min_steps: int
    window: int
    promote_success: float
    env: dict[str, Any] = field(default_factory=dict)
    reward: RewardWeights | None = None

    def env_config(self, base: EnvConfig | None = None) -> EnvConfig:
        """The stage's validated env settings."""
        return (base or load_env_config()).replace(**self.env)


@dataclass(frozen=True)
class Curriculum:
    name: str
    description: str
    ppo: PPOConfig
    stages: tuple[StageConfig, ...]

    def stage(self, i: int) -> StageConfig:
        if not 0 <= i < len(self.stages):
            raise ConfigError(f"curriculum {self.name!r} has stages 0..{len(self.stages) - 1}; got stage {i}")
        return self.stages[i]


def load_curriculum(name: str = "karl", path: Path | None = None) -> Curriculum:
    """Load and validate a curriculum by name (:data:`CURRICULA`) or from ``path``.

    A file with ``base = "<curriculum>"`` is a *variant*: the base's PPO settings and stages, with
    ``env`` overrides applied to every stage and ``steps = {{ "<stage>" = budget }}`` replacing
    stage budgets (the ablations of experiment E are variants).
    """
    if path is None:
        if name not in CURRICULA:
            raise UnknownNameError("curriculum", name, CURRICULA)
        path = builtin_path(f"curriculum_{name}")
    data = read_toml(path)
    check_version(data, 1, str(path))
    if "base" in data:
        return _load_variant(data, path, name)
    unknown = set(data) - {"version", "name", "description", "ppo", "stages"}
    if unknown:
        raise ConfigError(f"{path}: unknown keys {sorted(unknown)}")
    ppo = from_dict(PPOConfig, data.get("ppo", {}), f"{path}:ppo")
    stages = []
    for i, st in enumerate(data.get("stages", [])):
        where = f"{path}:stages[{i}]"
        st = dict(st)
        reward = from_dict(RewardWeights, st.pop("reward", {}), f"{where}.reward")
        stage = from_dict(StageConfig, {"index": i, **st, "reward": None}, where)
        stage = StageConfig(**{**stage.__dict__, "reward": reward})
        stage.env_config()  # validate the overrides now, not mid-training
        stages.append(stage)
    if not stages:
        raise ConfigError(f"{path}: needs at least one [[stages]] table")
    return Curriculum(data.get("name", name), data.get("description", ""), ppo, tuple(stages))


def _load_variant(data: dict[str, Any], path: Path, name: str) -> Curriculum:
    unknown = set(data) - {"version", "name", "description", "base", "env", "steps"}
    if unknown:
        raise ConfigError(f"{path}: unknown keys {sorted(unknown)} (a variant has base, env, steps)")
    if data["base"] == data.get("name") or data["base"] not in CURRICULA:
        raise ConfigError(f"{path}: base must be another curriculum, one of {', '.join(CURRICULA)}")
    base = load_curriculum(data["base"])
    env, steps = dict(data.get("env", {})), dict(data.get("steps", {}))
    stages = []
    for st in base.stages:
        budget = int(steps.pop(str(st.index), st.steps))
        stage = StageConfig(**{**st.__dict__, "env": {**st.env, **env}, "steps": budget})
        stage.env_config()
        stages.append(stage)
    if steps:
        raise ConfigError(f"{path}: steps names stages {sorted(steps)} that {base.name} does not have")
    return Curriculum(data.get("name", name), data.get("description", ""), base.ppo, tuple(stages))
