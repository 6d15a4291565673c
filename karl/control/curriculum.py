"""Curricula as data: ``config/curriculum_<name>.toml`` → validated :class:`Curriculum`.

A stage is a set of env overrides (on top of ``config/env.toml``), the eight reward
weights, a step budget and a promotion rule ("advance when the rolling success rate over
the last ``window`` episodes reaches ``promote_success``, after ``min_steps``").

A stage may end with **tails** (``tail = { steps = …, env = {…}, reward = {…} }``, or an array of
such tables run one after the other): once the stage's own training is done, ``steps`` more env
steps from the previous part's policy, with some env keys and reward weights changed (e.g. the
training judge, or a weight against needless motion near closure).  Each tail's overrides apply to
the *stage's* settings (not to the previous tail's), so every tail states all it changes.  The last
finished tail's policy is the stage's final one (:func:`karl.control.train.final_policy`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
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
class TailConfig:
    """The last part of a stage: ``steps`` env steps with ``env`` keys and ``reward`` weights overriding
    the stage's (only the keys given change)."""

    steps: int
    env: dict[str, Any] = field(default_factory=dict)
    reward: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class StageConfig:
    index: int
    steps: int
    min_steps: int
    window: int
    promote_success: float
    env: dict[str, Any] = field(default_factory=dict)
    reward: RewardWeights | None = None
    tails: tuple[TailConfig, ...] = ()

    def env_config(self, base: EnvConfig | None = None) -> EnvConfig:
        """The stage's validated env settings."""
        return (base or load_env_config()).replace(**self.env)

    @property
    def total_steps(self) -> int:
        """The stage's budget with its tails' (env steps)."""
        return self.steps + sum(t.steps for t in self.tails)

    def tail_stage(self, k: int = 1) -> "StageConfig":
        """The stage's ``k``-th tail (1-based) as a stage of its own: the tail's budget (no promotion: it
        runs its budget), the stage's env and weights with that tail's overrides."""
        if not 1 <= k <= len(self.tails):
            raise ConfigError(f"stage {self.index} has {len(self.tails)} tail(s); got tail {k}")
        tail = self.tails[k - 1]
        weights = self.reward.as_dict() if self.reward is not None else {}
        return StageConfig(
            index=self.index, steps=tail.steps, min_steps=tail.steps, window=self.window,
            promote_success=1.1, env={**self.env, **tail.env},
            reward=RewardWeights(**{**weights, **tail.reward}), tails=(),
        )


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
        tails = _tails(st.pop("tail", None), f"{where}.tail")
        stage = from_dict(StageConfig, {"index": i, **st, "reward": None}, where)
        stage = StageConfig(**{**stage.__dict__, "reward": reward, "tails": tails})
        stage.env_config()  # validate the overrides now, not mid-training
        for k in range(1, len(tails) + 1):
            stage.tail_stage(k).env_config()
        stages.append(stage)
    if not stages:
        raise ConfigError(f"{path}: needs at least one [[stages]] table")
    return Curriculum(data.get("name", name), data.get("description", ""), ppo, tuple(stages))


def _tails(data: Any, where: str) -> tuple[TailConfig, ...]:
    """A stage's ``tail``: one table or an array of tables, each validated by :func:`_tail`."""
    if data is None:
        return ()
    if isinstance(data, list):
        if not data:
            raise ConfigError(f"{where} is an empty array: give at least one tail table, or leave tail out")
        return tuple(_tail(t, f"{where}[{i}]") for i, t in enumerate(data))
    return (_tail(data, where),)


def _tail(data: Any, where: str) -> TailConfig:
    """One tail table, validated (reward keys must be reward terms, steps ≥ 1)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where} must be a table (or an array of tables): "
                          f"tail = {{ steps = N, env = {{...}}, reward = {{...}} }}")
    unknown = set(data) - {"steps", "env", "reward"}
    if unknown:
        raise ConfigError(f"{where}: unknown keys {sorted(unknown)} (a tail has steps, env, reward)")
    steps = data.get("steps")
    if not isinstance(steps, int) or isinstance(steps, bool) or steps < 1:
        raise ConfigError(f"{where}.steps must be a whole number of env steps ≥ 1 (got {steps!r})")
    env, reward = data.get("env", {}), data.get("reward", {})
    if not isinstance(env, dict) or not isinstance(reward, dict):
        raise ConfigError(f"{where}: env and reward must be tables")
    terms = {f.name for f in fields(RewardWeights)}
    bad = set(reward) - terms
    if bad:
        raise ConfigError(f"{where}.reward: unknown terms {sorted(bad)} (one of {', '.join(sorted(terms))})")
    for k, v in reward.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(f"{where}.reward.{k} must be a number (got {v!r})")
    return TailConfig(steps, dict(env), {k: float(v) for k, v in reward.items()})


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
