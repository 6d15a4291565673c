"""``karl bench judge``: how often the cheap kinematic judge and the physics judge disagree.

Both judges see the *same* closures: the env runs with ``judge = "physics"`` (each closure is a
MuJoCo session stepped inside the episode, :mod:`karl.task.grasp_event`), and in that mode it
still evaluates the kinematic judge on every closure and appends one
``(object, episode, kinematic_ok, physics_ok, reason)`` per finished closure to
``env.closure_log``.  A closure is *finished* when the physics judge has decided it (end of
closing, or end of the hold); a closure cut short by the episode's end (collision, time limit)
has no physics verdict and is counted apart (``closures_unfinished``).

Reported per object and pooled: closures, agreement, disagreement % with its 95 % Wilson
interval, the confusion matrix, the physics failure reasons (all failures, and those of the
closures the kinematic judge passed), and the cost of judging in physics: the share of
env-steps with a physics session live, the wall time per env-step of the physics-judged run
against the same episodes run with the kinematic judge, and the physics time per session step.

The driver is the PBVS baseline (:class:`karl.control.pbvs.PBVSController`) or the shipped KARL
policy (with its observation layout and method settings, as ``karl eval stage`` runs it).
Episodes 0 … N−1 of ``(seed, row)`` are run exactly as :func:`karl.eval.episodes.run_episodes`
does (every slot takes the next episode number; once all N have started, a finished slot
restarts an uncounted episode in which it holds still with the gripper open, so no physics
session lingers in it, and nothing it does is counted).
"""

from __future__ import annotations

import math
import os
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import numpy as np

from karl.errors import KarlError
from karl.task.config import EnvConfig, load_env_config

#: The disagreement the kinematic judge is held to (percent of finished closures).
TARGET_DISAGREEMENT_PCT = 5.0
CONTROLLERS = ("pbvs", "policy")

Controller = Callable[[Any, np.ndarray], np.ndarray]


try:
    from karl.eval.stats import wilson_interval
except ImportError:  # pragma: no cover - the evaluation package without its statistics module
    def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float | None, float | None]:
        """95 % Wilson score interval of ``k`` in ``n`` (fractions; None for n = 0), as
        :func:`karl.eval.stats.wilson_interval`."""
        if n <= 0:
            return None, None
        p = k / n
        d = 1.0 + z * z / n
        c = (p + z * z / (2 * n)) / d
        h = z * math.sqrt(p * (1.0 - p) / n + z * z / (4.0 * n * n)) / d
        return max(0.0, c - h), min(1.0, c + h)


# ---------------------------------------------------------------- controllers
def make_controller(name: str, cfg: EnvConfig) -> tuple[Controller, EnvConfig, dict[str, Any]]:
    """``(controller, env config it needs, description)`` for ``pbvs`` or ``policy``."""
    if name == "pbvs":
        from karl.control.pbvs import PBVSController

        pbvs = PBVSController()
        return (lambda env, obs: pbvs.act(env)), cfg, {"controller": "pbvs"}
    if name == "policy":
        from karl.assets import policy_path
        from karl.control.policy import KarlPolicy
        from karl.eval.stage_eval import method_settings

        path = policy_path("karl")
        pol = KarlPolicy.load(path)
        cfg = method_settings(cfg, pol.meta, pol.obs_layout)
        return (lambda env, obs: pol.act(obs)), cfg, {"controller": "policy", "policy": str(path),
                                                       "obs_layout": pol.obs_layout}
    raise KarlError(f"unknown controller {name!r}: use one of {', '.join(CONTROLLERS)}")


# ---------------------------------------------------------------- one run
class _SessionMeter:
    """Counts and times the physics judge's session steps (``advance``) and starts (``begin``) of
    envs still running a counted episode; wraps the judge instance's methods, nothing else."""

    def __init__(self, judge, active: np.ndarray) -> None:
        self.active = active
        self.steps = 0
        self.begins = 0
        self.advance_s = 0.0
        self.begin_s = 0.0
        advance, begin = judge.advance, judge.begin

        def timed_advance(i, *a, **k):
            t = time.perf_counter()
            try:
                return advance(i, *a, **k)
            finally:
                if self.active[i]:
                    self.steps += 1
                    self.advance_s += time.perf_counter() - t

        def timed_begin(i, *a, **k):
            t = time.perf_counter()
            try:
                return begin(i, *a, **k)
            finally:
                if self.active[i]:
                    self.begins += 1
                    self.begin_s += time.perf_counter() - t

        judge.advance, judge.begin = timed_advance, timed_begin


def run_judged(controller: Controller, cfg: EnvConfig, episodes: int, *, n_envs: int = 32, seed: int = 0,
               row: int = 0) -> dict[str, Any]:
    """Episodes 0 … ``episodes``−1 under ``cfg`` (either judge): outcomes, closures, closure log
    (physics judge), env-step counts and wall times."""
    from karl.task.env import BatchedEnv
    from karl.task.outcomes import OUTCOME_NAMES, OUTCOME_SUCCESS

    if episodes < 1:
        raise KarlError(f"episodes must be ≥ 1 (got {episodes})")
    n = max(1, min(n_envs, episodes))
    t_build = time.perf_counter()
    env = BatchedEnv(n, cfg, seed=seed, row=row)
    build_s = time.perf_counter() - t_build
    active = np.ones(n, bool)
    meter = _SessionMeter(env.phys_judge, active) if env.phys_judge is not None else None
    outcome = np.full(episodes, -1)
    closures = np.zeros(episodes, int)
    finished: set[int] = set()
    log: list[tuple] = []
    seen = 0
    batch_steps = active_steps = 0
    step_s = ctrl_s = 0.0
    clock = time.perf_counter
    obs = env._obs.copy()
    try:
        while active.any():
            t = clock()
            a = np.asarray(controller(env, obs), float).copy()
            a[~active, :6] = 0.0
            a[~active, 6] = -1.0  # finished slots hold still, gripper open
            t1 = clock()
            r = env.step(a)
            t2 = clock()
            ctrl_s += t1 - t
            step_s += t2 - t1
            batch_steps += 1
            active_steps += int(active.sum())
            new = env.closure_log[seen:]
            seen = len(env.closure_log)
            log += [c for c in new if c[1] < episodes and c[1] not in finished]
            fin = np.flatnonzero((r.terminated | r.truncated) & active)
            if fin.size:
                ep = env.episode_index[fin]
                outcome[ep] = env.outcome[fin]
                closures[ep] = env.closures[fin]
                finished.update(ep.tolist())
                more = fin[: max(0, episodes - env._next_episode)]
                active[np.setdiff1d(fin, more)] = False
                # every finished slot restarts: a counted episode, or (slots no longer needed) an
                # uncounted one that holds still, so no physics session lingers in a finished slot
                env.reset(fin)
            obs = env._obs.copy()
    finally:
        env.close()
    codes = Counter(outcome.tolist())
    out: dict[str, Any] = {
        "judge": cfg.judge, "episodes": episodes, "n_envs": n,
        "success_pct": 100.0 * float(np.mean(outcome == OUTCOME_SUCCESS)),
        "outcomes_pct": {OUTCOME_NAMES.get(c, str(c)): 100.0 * k / episodes for c, k in sorted(codes.items())},
        "closures_started": int(closures.sum()),
        "batch_steps": batch_steps, "env_steps": batch_steps * n, "active_env_steps": active_steps,
        "build_s": build_s, "step_s": step_s, "controller_s": ctrl_s,
        "us_per_env_step": 1e6 * step_s / max(batch_steps * n, 1),
        "ms_per_batch_step": 1e3 * step_s / max(batch_steps, 1),
        "closure_log": log,
    }
    if meter is not None:
        out["physics"] = {"session_steps": meter.steps, "session_begins": meter.begins,
                          "advance_s": meter.advance_s, "begin_s": meter.begin_s}
    return out


# ---------------------------------------------------------------- tables
def agreement(log: list[tuple]) -> dict[str, Any]:
    """Agreement figures of closure-log entries ``(object, episode, kin_ok, phys_ok, reason)``."""
    kin = np.array([bool(c[2]) for c in log], bool)
    phys = np.array([bool(c[3]) for c in log], bool)
    n = len(log)
    confusion = {
        "kin_pass_phys_pass": int(np.sum(kin & phys)), "kin_pass_phys_fail": int(np.sum(kin & ~phys)),
        "kin_fail_phys_pass": int(np.sum(~kin & phys)), "kin_fail_phys_fail": int(np.sum(~kin & ~phys)),
    }
    agree = confusion["kin_pass_phys_pass"] + confusion["kin_fail_phys_fail"]
    disagree = n - agree
    lo, hi = wilson_interval(disagree, n)
    reasons = Counter(c[4] or "?" for c in log if not c[3])
    reasons_kin_pass = Counter(c[4] or "?" for c in log if c[2] and not c[3])
    return {
        "closures": n, "agree": agree, "disagree": disagree,
        "agreement_pct": 100.0 * agree / n if n else None,
        "disagreement_pct": 100.0 * disagree / n if n else None,
        "disagreement_ci95_pct": [None if lo is None else 100.0 * lo, None if hi is None else 100.0 * hi],
        "within_target": (100.0 * disagree / n <= TARGET_DISAGREEMENT_PCT) if n else None,
        "confusion": confusion,
        "kinematic_pass_pct": 100.0 * float(kin.mean()) if n else None,
        "physics_pass_pct": 100.0 * float(phys.mean()) if n else None,
        "physics_failure_reasons": dict(reasons.most_common()),
        "physics_failure_reasons_when_kinematic_passed": dict(reasons_kin_pass.most_common()),
    }


def judging_cost(phys: dict[str, Any], kin: dict[str, Any]) -> dict[str, Any]:
    """The cost of judging in physics, from the physics-judged run and the kinematic run."""
    p = phys["physics"]
    per_session_ms = 1e3 * (p["advance_s"] + p["begin_s"]) / max(p["session_steps"], 1)
    kin_us = kin["us_per_env_step"]
    return {
        "env_steps_with_physics_session_pct": 100.0 * p["session_steps"] / max(phys["active_env_steps"], 1),
        "physics_session_steps": p["session_steps"], "physics_sessions": p["session_begins"],
        "physics_ms_per_session_step": per_session_ms,
        "physics_begin_ms": 1e3 * p["begin_s"] / max(p["session_begins"], 1),
        "physics_share_of_step_time_pct": 100.0 * (p["advance_s"] + p["begin_s"]) / max(phys["step_s"], 1e-12),
        "us_per_env_step_kinematic_run": kin_us,
        "us_per_env_step_physics_run": phys["us_per_env_step"],
        "physics_run_slowdown": phys["us_per_env_step"] / kin_us if kin_us else None,
        # an env-step whose closure is judged in physics: the kinematic step plus one session step
        "us_per_physics_judged_env_step": kin_us + 1e3 * per_session_ms,
        "physics_judged_over_kinematic_step": (kin_us + 1e3 * per_session_ms) / kin_us if kin_us else None,
    }


def bench_judge(episodes: int = 200, objects: str = "cylinder", controller: str = "pbvs", *, n_envs: int = 32,
                seed: int = 0, cfg: EnvConfig | None = None,
                on_progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Kinematic vs physics judge on the same closures, ``episodes`` episodes per object.

    ``objects``: an object name or a set (``builtin`` …, :func:`karl.objects.sets.resolve_objects`).
    Each object's episodes also run once with the kinematic judge (same seed, same episodes) for
    the cost comparison and the two judges' success rates.
    """
    from karl.objects.sets import resolve_objects

    if controller not in CONTROLLERS:
        raise KarlError(f"unknown controller {controller!r}: use one of {', '.join(CONTROLLERS)}")
    names = resolve_objects(objects)
    base = cfg or load_env_config()
    ctrl, base, desc = make_controller(controller, base)
    t0 = time.perf_counter()
    per_object: dict[str, Any] = {}
    pooled_log: list[tuple] = []
    runs: dict[str, list[dict]] = {"physics": [], "kinematic": []}
    for name in names:
        if on_progress:
            on_progress(name)
        res = {}
        for judge in ("physics", "kinematic"):
            cfg_j = base.replace(object=name, judge=judge)
            res[judge] = run_judged(ctrl, cfg_j, episodes, n_envs=n_envs, seed=seed)
            runs[judge].append(res[judge])
        log = res["physics"].pop("closure_log")
        res["kinematic"].pop("closure_log")
        pooled_log += log
        unfinished = res["physics"]["closures_started"] - len(log)
        per_object[name] = {
            **agreement(log), "closures_unfinished": unfinished,
            "success_pct": {"physics_judge": res["physics"]["success_pct"],
                            "kinematic_judge": res["kinematic"]["success_pct"]},
            "cost": judging_cost(res["physics"], res["kinematic"]),
            "runs": res,
        }
    total = lambda judge, key: sum(r[key] for r in runs[judge])  # noqa: E731
    pooled_phys = {"physics": {k: sum(r["physics"][k] for r in runs["physics"])
                               for k in ("session_steps", "session_begins", "advance_s", "begin_s")},
                   "active_env_steps": total("physics", "active_env_steps"), "step_s": total("physics", "step_s"),
                   "us_per_env_step": 1e6 * total("physics", "step_s") / max(total("physics", "env_steps"), 1)}
    pooled_kin = {"us_per_env_step": 1e6 * total("kinematic", "step_s") / max(total("kinematic", "env_steps"), 1)}
    out: dict[str, Any] = {
        "conditions": {
            "objects": names, "episodes_per_object": episodes, **desc, "seed": seed, "n_envs": n_envs,
            "limit_profile": base.limit_profile, "judges": "physics (verdict) vs kinematic (same closures)",
            "control_hz": base.control_hz, "episode_time_s": base.episode_time, "workspace": base.workspace,
            "motions": dict(base.motions), "blackout_prob": base.blackout_prob,
            "close_distance_m": base.close_distance, "close_max_rel_speed_m_s": base.close_max_rel_speed,
            "obs_layout": base.obs_layout, "reacquire": base.reacquire,
            "machine_cores": os.cpu_count(), "load1_at_start": round(os.getloadavg()[0], 2),
        },
        "target_disagreement_pct": TARGET_DISAGREEMENT_PCT,
        **agreement(pooled_log),
        "closures_unfinished": sum(o["closures_unfinished"] for o in per_object.values()),
        "cost": judging_cost(pooled_phys, pooled_kin),
        "wall_s": time.perf_counter() - t0,
    }
    if len(names) > 1:
        out["per_object"] = per_object
    else:
        out["runs"] = per_object[names[0]]["runs"]
        out["success_pct"] = per_object[names[0]]["success_pct"]
    return out
