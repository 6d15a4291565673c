"""Run a controller on N batched envs for a fixed number of episodes and tabulate outcomes.

Each env slot runs its own quota of episodes (``ceil(episodes / n_envs)``, trimmed so the
total is exact) so short episodes are not over-represented.  Outcomes follow the paper's
metrics (percent of episodes): success, timeout, collision, tracking failure, plus
karl's grasp failure (attempts exhausted); total failure = 100 − success.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from karl.task.rewards import RewardWeights
from karl.task.env import OUTCOME_NAMES, OUTCOME_RUNNING, BatchedEnv
from karl.task.config import EnvConfig

Controller = Callable[[BatchedEnv, np.ndarray], np.ndarray]


@dataclass
class EvalResult:
    episodes: int
    rates: dict[str, float]  # percent per outcome name
    median_time_to_grasp: float  # s (successful episodes)
    ever_lost_rate: float  # percent of episodes in which the object left the view at least once
    wall_s: float
    outcome_codes: np.ndarray = field(default_factory=lambda: np.zeros(0, int))  # per episode, ``OUTCOME_*``
    times_to_grasp: np.ndarray = field(default_factory=lambda: np.zeros(0))  # per episode, s (NaN: no grasp)

    def as_dict(self) -> dict[str, Any]:
        return {
            "episodes": self.episodes,
            **{f"{k}_pct": v for k, v in self.rates.items()},
            "total_failure_pct": 100.0 - self.rates.get("success", 0.0),
            "median_time_to_grasp_s": self.median_time_to_grasp,
            "ever_lost_pct": self.ever_lost_rate,
            "wall_s": self.wall_s,
        }


def policy_controller(policy) -> Controller:
    return lambda sim, obs: policy.act(obs)


def run_episodes(
    controller: Controller,
    cfg: EnvConfig,
    episodes: int,
    *,
    n_envs: int = 64,
    seed: int = 0,
    reward_weights: RewardWeights | None = None,
    on_progress: Callable[[int, int], None] | None = None,
) -> EvalResult:
    """Evaluate ``controller`` on ``episodes`` episodes of ``cfg``'s distribution."""
    import time

    t0 = time.perf_counter()
    n_envs = max(1, min(n_envs, episodes))
    sim = BatchedEnv(n_envs, cfg, reward_weights, seed=seed)
    quota = np.full(n_envs, episodes // n_envs)
    quota[: episodes % n_envs] += 1
    done_count = np.zeros(n_envs, int)
    outcomes: list[int] = []
    ttg: list[float] = []
    lost: list[bool] = []
    obs = sim._obs.copy()
    active = quota > 0
    while active.any():
        r = sim.step(controller(sim, obs))
        fin = np.flatnonzero((r.terminated | r.truncated) & active)
        for i in fin:
            outcomes.append(int(sim.outcome[i]))
            ttg.append(float(sim.time_to_grasp[i]))
            lost.append(bool(sim.ever_lost[i]))
        done_count[fin] += 1
        active = done_count < quota
        if fin.size:
            sim.reset(fin)
            if on_progress:
                on_progress(len(outcomes), episodes)
        obs = sim._obs.copy()
    oc = np.array(outcomes)
    rates = {
        name: 100.0 * float(np.mean(oc == code)) for code, name in OUTCOME_NAMES.items() if code != OUTCOME_RUNNING
    }
    t = np.array(ttg)
    med = float(np.nanmedian(t)) if np.isfinite(t).any() else float("nan")
    return EvalResult(len(oc), rates, med, 100.0 * float(np.mean(lost)), time.perf_counter() - t0, oc, t)
