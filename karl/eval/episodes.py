"""Run a controller on batched envs for an exact set of episodes and tabulate outcomes.

Episodes are numbered 0 … N−1; episode ``k`` draws its start, motion, loss schedule and noise from
the stream keyed by ``(seed, row, k)`` (:mod:`karl.task.env`), whichever env slot runs it and
whatever the method's control rate — so every method meets the same N episodes.  Slots take the
next episode number as they finish and stop once all N have started, so short episodes are not
over-represented.  Outcomes follow the paper's metrics (:mod:`karl.task.outcomes`); rates carry
95 % Wilson intervals (:mod:`karl.eval.stats`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from karl.eval.stats import percentiles, wilson_interval
from karl.task.config import EnvConfig
from karl.task.env import BatchedEnv
from karl.task.outcomes import OUTCOME_COLLISION, OUTCOME_NAMES, OUTCOME_RUNNING, OUTCOME_SUCCESS
from karl.task.rewards import RewardWeights

Controller = Callable[[BatchedEnv, np.ndarray], np.ndarray]

#: Per-episode records kept by :func:`run_episodes` (arrays ordered by episode number).
RECORDS = ("outcome", "time_to_grasp", "ever_lost", "peak_tcp_speed", "premature", "closures", "collision_kind",
           "collision_phase")


@dataclass
class EvalResult:
    """Outcomes of ``episodes`` episodes (arrays indexed by episode number)."""

    episodes: int
    wall_s: float
    outcome_codes: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    times_to_grasp: np.ndarray = field(default_factory=lambda: np.zeros(0))  # s, NaN: no grasp
    ever_lost: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    peak_tcp_speed: np.ndarray = field(default_factory=lambda: np.zeros(0))  # m/s
    premature: np.ndarray = field(default_factory=lambda: np.zeros(0, int))  # premature grasps per episode
    closures: np.ndarray = field(default_factory=lambda: np.zeros(0, int))  # closures started per episode
    conditions: dict[str, Any] = field(default_factory=dict)
    #: what each collision touched (index into ``karl.sim.collisions.COLLISION_KINDS``, 0 = no collision)
    collision_kind: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    #: the grasp phase each collision happened in (index into ``karl.task.grasp_event.PHASE_NAMES``, −1 = none)
    collision_phase: np.ndarray = field(default_factory=lambda: np.zeros(0, int))

    @property
    def rates(self) -> dict[str, float]:
        """Percent of episodes per outcome name."""
        return outcome_rates(self.outcome_codes)

    @property
    def median_time_to_grasp(self) -> float | None:
        ok = self.outcome_codes == OUTCOME_SUCCESS
        return float(np.median(self.times_to_grasp[ok])) if ok.any() else None

    def as_dict(self) -> dict[str, Any]:
        return summarise(self)

    @staticmethod
    def concat(parts: list["EvalResult"]) -> "EvalResult":
        """Pool several results (e.g. the rows of a table, or one result per object)."""
        cat = lambda name: np.concatenate([getattr(p, name) for p in parts])  # noqa: E731
        return EvalResult(sum(p.episodes for p in parts), sum(p.wall_s for p in parts), cat("outcome_codes"),
                          cat("times_to_grasp"), cat("ever_lost"), cat("peak_tcp_speed"), cat("premature"),
                          cat("closures"), dict(parts[0].conditions) if parts else {}, cat("collision_kind"),
                          cat("collision_phase"))


def outcome_rates(codes: np.ndarray) -> dict[str, float]:
    """Percent of episodes per outcome name (NaN-free: 0 episodes give 0.0 and count 0)."""
    n = max(int(codes.size), 1)
    return {name: 100.0 * float(np.sum(codes == code)) / n for code, name in OUTCOME_NAMES.items()
            if code != OUTCOME_RUNNING}


def collision_breakdown(res: EvalResult) -> dict[str, float]:
    """Percent of all episodes that ended in a collision, per what the collision touched
    (:data:`karl.sim.collisions.COLLISION_KINDS`; kinds that did not occur are left out)."""
    from karl.sim.collisions import COLLISION_KINDS

    n = int(res.outcome_codes.size)
    hit = res.outcome_codes == OUTCOME_COLLISION
    if n == 0 or res.collision_kind.size != n:
        return {}
    kinds = res.collision_kind[hit]
    return {COLLISION_KINDS[k]: 100.0 * float(np.sum(kinds == k)) / n for k in range(1, len(COLLISION_KINDS))
            if np.any(kinds == k)}


def collision_phases(res: EvalResult) -> dict[str, float]:
    """Percent of all episodes that ended in a collision, per grasp phase the collision happened in
    (``open`` = the approach, ``closing``, ``reopening`` after a failed grasp; phases that did not
    occur are left out)."""
    from karl.task.grasp_event import PHASE_NAMES

    n = int(res.outcome_codes.size)
    if n == 0 or res.collision_phase.size != n:
        return {}
    ph = res.collision_phase[res.outcome_codes == OUTCOME_COLLISION]
    return {name: 100.0 * float(np.sum(ph == k)) / n for k, name in enumerate(PHASE_NAMES) if np.any(ph == k)}


def summarise(res: EvalResult) -> dict[str, Any]:
    """JSON-able summary: ``<outcome>_pct`` with ``<outcome>_ci95`` (Wilson, percent), total failure,
    time to grasp, ever-lost and premature-grasp rates, peak TCP speed p50 / p95 / max."""
    n = int(res.outcome_codes.size)
    out: dict[str, Any] = {"episodes": n}
    for code, name in OUTCOME_NAMES.items():
        if code == OUTCOME_RUNNING:
            continue
        k = int(np.sum(res.outcome_codes == code))
        lo, hi = wilson_interval(k, n)
        out[f"{name}_pct"] = 100.0 * k / n if n else None
        out[f"{name}_ci95"] = [None if lo is None else 100.0 * lo, None if hi is None else 100.0 * hi]
    out["total_failure_pct"] = None if out["success_pct"] is None else 100.0 - out["success_pct"]
    ok = res.outcome_codes == OUTCOME_SUCCESS
    t50, t95 = percentiles(res.times_to_grasp[ok], (50, 95)) if ok.any() else (None, None)
    out["median_time_to_grasp_s"] = t50
    out["p95_time_to_grasp_s"] = t95
    out["ever_lost_pct"] = 100.0 * float(np.mean(res.ever_lost)) if n else None
    out["premature_grasp_pct"] = 100.0 * float(np.mean(res.premature > 0)) if n else None
    out["closures_per_episode"] = float(np.mean(res.closures)) if n else None
    p50, p95, pmax = percentiles(res.peak_tcp_speed, (50, 95, 100)) if n else (None, None, None)
    out["peak_tcp_speed_m_s"] = {"p50": p50, "p95": p95, "max": pmax}
    out["collisions_by_kind_pct"] = collision_breakdown(res)
    out["collisions_by_phase_pct"] = collision_phases(res)
    out["wall_s"] = res.wall_s
    return out


def policy_controller(policy) -> Controller:
    return lambda sim, obs: policy.act(obs)


def run_episodes(
    controller: Controller,
    cfg: EnvConfig,
    episodes: int,
    *,
    n_envs: int = 64,
    seed: int = 0,
    row: int = 0,
    reward_weights: RewardWeights | None = None,
    obj=None,
    on_progress: Callable[[int, int], None] | None = None,
    on_finished: Callable[[BatchedEnv, np.ndarray], None] | None = None,
) -> EvalResult:
    """Evaluate ``controller`` on episodes 0 … ``episodes``−1 of ``(seed, row)`` (module docstring).

    ``on_finished(sim, idx)`` sees the env slots ``idx`` whose episodes just ended, in their final state
    (before they are reset)."""
    if episodes < 1:
        raise ValueError(f"episodes must be ≥ 1 (got {episodes})")
    t0 = time.perf_counter()
    n_envs = max(1, min(n_envs, episodes))
    sim = BatchedEnv(n_envs, cfg, reward_weights, seed=seed, obj=obj, row=row)
    rec = {k: np.zeros(episodes) for k in RECORDS}
    rec["time_to_grasp"][:] = np.nan
    done = 0
    active = np.ones(n_envs, bool)
    obs = sim._obs.copy()
    try:
        while active.any():
            r = sim.step(controller(sim, obs))
            fin = np.flatnonzero((r.terminated | r.truncated) & active)
            if fin.size:
                ep = sim.episode_index[fin]
                for k in RECORDS:
                    rec[k][ep] = getattr(sim, k)[fin]
                if on_finished:
                    on_finished(sim, fin)
                done += fin.size
                more = fin[: max(0, episodes - sim._next_episode)]
                stop = np.setdiff1d(fin, more)
                active[stop] = False
                if more.size:
                    sim.reset(more)
                if on_progress:
                    on_progress(done, episodes)
            obs = sim._obs.copy()
    finally:
        sim.close()
    return EvalResult(
        episodes, time.perf_counter() - t0, rec["outcome"].astype(int), rec["time_to_grasp"],
        rec["ever_lost"].astype(bool), rec["peak_tcp_speed"], rec["premature"].astype(int),
        rec["closures"].astype(int), conditions(cfg, sim.obj.name), rec["collision_kind"].astype(int),
        rec["collision_phase"].astype(int),
    )


def conditions(cfg: EnvConfig, object_name: str) -> dict[str, Any]:
    """What a number was measured under: object, arm limits, judge (with the physics judge's finger-stall
    rule, ``robot.toml [grasp_judge]``), perception, time limit."""
    from karl.sim.config import load_robot_config

    return {
        "object": object_name, "limit_profile": cfg.limit_profile, "judge": cfg.judge,
        **({"finger_stall": load_robot_config().grasp_judge.finger_stall} if cfg.judge == "physics" else {}),
        "perception": "oracle (calibrated noise) + measured re-registration model"
        if cfg.reacquire == "reregister" else "oracle (calibrated noise), no re-registration",
        "control_hz": cfg.control_hz, "episode_time_s": cfg.episode_time, "workspace": cfg.workspace,
        "motions": dict(cfg.motions), "blackout_prob": cfg.blackout_prob,
        **({"blackout_trigger": cfg.blackout_trigger} if cfg.blackout_prob > 0 else {}),
        **({"trajectory": cfg.trajectory} if cfg.trajectory else {}),
    }
