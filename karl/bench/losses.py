"""``karl bench losses``: why episodes with a forced tracking loss fail.

Runs one row of an experiment (by default experiment D's ``tracking loss`` row) for one method, split evenly
over a set of objects as ``karl eval`` splits it (episode ``k`` of object ``j`` keyed by ``(seed, 100 r + j, k)``),
and records every episode's state at its end:

* the outcome, the end time ``t_end_s`` and the forced blackout's window ``[blackout_start_s, blackout_end_s)``
  (``inf`` when the episode drew none or it never began);
* perception at the end: the mask present (``visible``), a re-registration under way (``reregistering``),
  attempts and recoveries so far, the tracking-failure clock (``lost_search_s``);
* the estimate at the end: the EKF mean's distance from the true object position (``ekf_pos_err_m``, world frame)
  and its 3σ radius (``ekf_sigma3_m``);
* the motion: disruptive or not, spikes so far; the grasp phase at the end and the collision's phase and kind
  (what it touched, :data:`karl.sim.collisions.COLLISION_KINDS`);
* the grasping: closures started (``closures``), closures that failed (``failed_grasps``), closures the
  premature-grasp guard refused or that began on a stale estimate (``premature_grasps``), and the pool grasp
  selected at the end (``grasp_index``).

Tracking failures are split by cause (:func:`tracking_failure_cause`):

* ``reregistering``: the object is back in view and a re-registration is under way when the clock runs out;
* ``in_view_unregistered``: in view, no registration under way (the last one failed and none started since);
* ``out_of_view_estimate_off``: out of view and the EKF mean more than ``off_m`` (5 cm) from the object, so the
  camera aimed by the estimate looks at the wrong place (a spike or a bounce the filter could not see);
* ``out_of_view_estimate_on``: out of view although the estimate is within ``off_m``: the controller did not
  bring it into view.

Collisions are split by when they came: before the blackout began, during it, or after it ended, and by what
they touched.  Success and tracking failures are given per blackout length (1–1.5, 1.5–2, 2–2.5, 2.5–3 s);
success, tracking failures, collisions and timeouts for disruptive and regular motion and per object.  Every rate
carries its 95 % Wilson interval.  The summary also gives closures and failed grasps per episode and the time to
success (p10 / p50 / p90, s).

With the physics judge every judged closure gets a record too (``closure_records``, :func:`new_closure_records`):
both judges' verdicts, the physics judge's reason for a failure (``karl.sim.grasp_physics``: ``closure:no_contact``,
``closure:fingers_inside_object``, ``not_lifted``, ...) and how the closure began (time, selected grasp, the gripper
keypoints' mean distance to it on the estimate and their largest on the true object, rotation error, speed
relative to the object, fresh pose or not).  ``summary["closures"]`` gives, per object and overall, the share physics held, the failure
reasons and the start distance of held and failed closures.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from karl.errors import ConfigError

#: EKF mean farther than this from the object (m): the estimate is "off" (:func:`tracking_failure_cause`).
OFF_M = 0.05
#: Blackout-length bins (s) of the per-length table.
LENGTH_BINS = (1.0, 1.5, 2.0, 2.5, 3.0 + 1e-9)
CAUSES = ("reregistering", "in_view_unregistered", "out_of_view_estimate_off", "out_of_view_estimate_on")


def episode_records(sim, idx: np.ndarray, obj: str, dt: float) -> list[dict[str, Any]]:
    """One record per env slot in ``idx`` of ``sim`` (a :class:`~karl.task.env.BatchedEnv` whose episodes just
    ended, before their reset); see the module docstring for the fields."""
    from karl.sim.collisions import COLLISION_KINDS
    from karl.task.outcomes import OUTCOME_NAMES

    p_err = np.linalg.norm(sim.ekf.p[idx] - sim.T_world_obj_true[idx, :3, 3], axis=1)
    sigma3 = np.asarray(sim.ekf.pos_sigma3)[idx]
    out = []
    for k, i in enumerate(np.asarray(idx).tolist()):
        start, end = float(sim.blackout[i, 0]), float(sim.blackout[i, 1])
        out.append({
            "object": obj, "episode": int(sim.episode_index[i]), "outcome": OUTCOME_NAMES[int(sim.outcome[i])],
            "t_end_s": round(float(sim.steps[i]) * dt, 6),
            "blackout_start_s": start, "blackout_end_s": end,
            "blackout_length_s": end - start if math.isfinite(start) else 0.0,
            "visible": bool(sim.visible[i]), "reregistering": bool(sim.reacq.pending[i]),
            "registrations": int(sim.reacq.attempts[i]), "recoveries": int(sim.reacq.recoveries[i]),
            "lost_search_s": float(sim.lost_search_time[i]),
            "ekf_pos_err_m": float(p_err[k]), "ekf_sigma3_m": float(sigma3[k]),
            "disruptive": bool(sim.motion.spike_cfg[i, 0] > 0), "spikes": int(sim.motion.spike_k[i]),
            "phase_at_end": int(sim.phase[i]), "collision_phase": int(sim.collision_phase[i]),
            "collision_kind": COLLISION_KINDS[int(sim.collision_kind[i])],
            "closures": int(sim.closures[i]), "failed_grasps": int(sim.attempts[i]),
            "premature_grasps": int(sim.premature[i]), "grasp_index": int(sim.grasp_idx[i]),
        })
    return out


def new_closure_records(sim, seen: list[int]) -> list[dict[str, Any]]:
    """The closures ``sim`` (a :class:`~karl.task.env.BatchedEnv` with the physics judge) judged since
    ``seen[0]`` of its ``closure_log`` (``seen`` is advanced): object, episode, both verdicts, the physics
    judge's reason for a failure, and how the closure began (``BatchedEnv.closure_details``)."""
    log, details = sim.closure_log, sim.closure_details
    out = [{"object": obj, "episode": ep, "kinematic_ok": kin, "physics_ok": phys, "reason": why, **d}
           for (obj, ep, kin, phys, why), d in zip(log[seen[0]:], details[seen[0]:])]
    seen[0] = len(log)
    return out


def summarise_closures(closures: list[dict[str, Any]]) -> dict[str, Any]:
    """Per object and overall: closures judged, the share physics held (95 % Wilson interval), the physics
    judge's reasons for the failures, and how far the gripper keypoints were from the selected grasp when
    the held and the failed closures began (mean keypoint distance on the estimate, p10 / p50 / p90, m)."""
    def group(cs: list[dict[str, Any]]) -> dict[str, Any]:
        held = [c for c in cs if c["physics_ok"]]
        failed = [c for c in cs if not c["physics_ok"]]
        return {"closures": len(cs), "held": _rate(len(held), len(cs)),
                "failure_reasons": dict(Counter(c["reason"] or "unknown" for c in failed).most_common()),
                "start_dist_est_m": {"held": _quantiles([c["dist_est_m"] for c in held]),
                                     "failed": _quantiles([c["dist_est_m"] for c in failed])}}

    by_object = {o: group([c for c in closures if c["object"] == o])
                 for o in dict.fromkeys(c["object"] for c in closures)}
    return {"all": group(closures), "by_object": by_object}


def tracking_failure_cause(rec: dict[str, Any], off_m: float = OFF_M) -> str:
    """The cause (:data:`CAUSES`) of a tracking failure's record."""
    if rec["visible"]:
        return "reregistering" if rec["reregistering"] else "in_view_unregistered"
    return "out_of_view_estimate_off" if rec["ekf_pos_err_m"] > off_m else "out_of_view_estimate_on"


def collision_timing(rec: dict[str, Any]) -> str:
    """``before_blackout``, ``during_blackout``, ``after_blackout`` or ``no_blackout`` for a record."""
    if not math.isfinite(rec["blackout_start_s"]):
        return "no_blackout"
    t = rec["t_end_s"]
    if t < rec["blackout_start_s"] - 1e-9:
        return "before_blackout"
    return "during_blackout" if t < rec["blackout_end_s"] - 1e-9 else "after_blackout"


def _rate(k: int, n: int) -> dict[str, Any]:
    from karl.eval.stats import wilson_interval

    lo, hi = wilson_interval(k, n)
    return {"n": n, "k": k, "pct": 100.0 * k / n if n else None,
            "ci95": [100.0 * lo, 100.0 * hi] if n else None}


def summarise_records(recs: list[dict[str, Any]], off_m: float = OFF_M) -> dict[str, Any]:
    """The tables of the module docstring from :func:`episode_records` records."""
    n = len(recs)
    outcomes = Counter(r["outcome"] for r in recs)
    tf = [r for r in recs if r["outcome"] == "tracking_failure"]
    col = [r for r in recs if r["outcome"] == "collision"]
    causes = Counter(tracking_failure_cause(r, off_m) for r in tf)

    def group(sel: Callable[[dict], bool]) -> dict[str, Any]:
        g = [r for r in recs if sel(r)]
        return {o: _rate(sum(r["outcome"] == o for r in g), len(g))
                for o in ("success", "tracking_failure", "collision", "timeout")}

    lengths = {}
    for lo, hi in zip(LENGTH_BINS[:-1], LENGTH_BINS[1:]):
        lengths[f"{lo:g}-{min(hi, 3.0):g} s"] = group(
            lambda r, lo=lo, hi=hi: math.isfinite(r["blackout_start_s"]) and lo <= r["blackout_length_s"] < hi)
    return {
        "episodes": n,
        "outcomes": {k: _rate(v, n) for k, v in sorted(outcomes.items())},
        "tracking_failure_causes": {c: causes.get(c, 0) for c in CAUSES},
        "tracking_failure_ekf_pos_err_m": _quantiles([r["ekf_pos_err_m"] for r in tf]),
        "collision_timing": dict(Counter(collision_timing(r) for r in col)),
        "collision_after_blackout_s": _quantiles([r["t_end_s"] - r["blackout_end_s"] for r in col
                                                  if collision_timing(r) == "after_blackout"]),
        "by_blackout_length": lengths,
        "by_motion": {"disruptive": group(lambda r: r["disruptive"]), "regular": group(lambda r: not r["disruptive"])},
        "by_object": {o: group(lambda r, o=o: r["object"] == o) for o in dict.fromkeys(r["object"] for r in recs)},
        "closures_per_episode": _mean([r["closures"] for r in recs if "closures" in r]),
        "failed_grasps_per_episode": _mean([r["failed_grasps"] for r in recs if "failed_grasps" in r]),
        "time_to_success_s": _quantiles([r["t_end_s"] for r in recs if r["outcome"] == "success"]),
        "collision_kinds": dict(Counter(r["collision_kind"] for r in col if "collision_kind" in r)),
        "off_m": off_m,
    }


def _mean(x: list[float]) -> float | None:
    return float(np.mean(x)) if x else None


def _quantiles(x: list[float]) -> dict[str, float] | None:
    if not x:
        return None
    q = np.percentile(np.asarray(x, float), [10, 50, 90])
    return {"p10": float(q[0]), "p50": float(q[1]), "p90": float(q[2])}


def bench_losses(
    *, method: str = "karl", experiment: str = "tracking-loss", row: str = "tracking loss",
    objects: str | None = None, episodes: int = 40, seed: int = 5000, judge: str = "physics",
    policy: Path | None = None, n_envs: int = 64, on_progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run ``episodes`` per object of ``row`` of ``experiment`` for ``method`` (its shipped policy, or
    ``policy``), judged by ``judge``; returns the summary (:func:`summarise_records`) and the records.

    ``objects``: for a row without objects of its own, the objects to split it over (default ``"builtin"``);
    for a row that names its objects, a subset of them (default: all), each keyed as the row's table keys it,
    so its episodes are the table's."""
    from karl.assets import policy_path
    from karl.control.policy import KarlPolicy
    from karl.eval.episodes import run_episodes
    from karl.eval.experiments import PBVS, get_experiment, method_controller
    from karl.objects.sets import resolve_objects

    if episodes < 1 or n_envs < 1:
        raise ConfigError(f"--episodes and --envs must be ≥ 1 (got {episodes}, {n_envs})")
    exp = get_experiment(experiment)
    rows = {r.name: (i, r) for i, r in enumerate(exp.rows)}
    if row not in rows:
        raise ConfigError(f"experiment {experiment!r} has no row {row!r}: use one of {', '.join(rows)}")
    methods = {m.name: m for m in exp.methods}
    if method not in methods:
        raise ConfigError(f"experiment {experiment!r} has no method {method!r}: use one of {', '.join(methods)}")
    r_i, r = rows[row]
    m = methods[method]
    names = resolve_objects(r.objects or objects or "builtin")
    keep = names
    if r.objects and objects:
        keep = resolve_objects(objects)
        extra = [n for n in keep if n not in names]
        if extra:
            raise ConfigError(f"row {row!r} of {experiment!r} runs {', '.join(names)}; --object "
                              f"{', '.join(extra)} is not among them (leave --object out for all)")
    pol = None
    if m.policy != PBVS:
        pol = KarlPolicy.load(policy or (Path(m.policy) if m.policy.endswith(".pt") else policy_path(m.policy)))
    controller, cfg = method_controller(m, pol, exp.env_config(r, m))
    cfg = cfg.replace(judge=judge)
    recs: list[dict[str, Any]] = []
    closures: list[dict[str, Any]] = []
    for j, name in enumerate(names):
        if name not in keep:
            continue
        if on_progress:
            on_progress(name)
        c = cfg.replace(object=name)
        seen = [0]

        def finished(sim, idx, name=name, dt=c.dt, seen=seen):
            recs.extend(episode_records(sim, idx, name, dt))
            closures.extend(new_closure_records(sim, seen))

        run_episodes(controller, c, episodes, n_envs=n_envs, seed=seed, row=100 * r_i + j, on_finished=finished)
    ran = [n for n in names if n in keep]
    recs.sort(key=lambda x: (names.index(x["object"]), x["episode"]))
    # a slot whose episode ended keeps stepping until the batch is done: keep only the closures judged
    # inside their episode
    t_end = {(r["object"], r["episode"]): r["t_end_s"] for r in recs}
    closures = [c for c in closures if c["t_judged_s"] <= t_end.get((c["object"], c["episode"]), -1.0) + 1e-9]
    closures.sort(key=lambda x: (names.index(x["object"]), x["episode"], x["t_start_s"]))
    summary = summarise_records(recs)
    summary["closures"] = summarise_closures(closures)
    return {"experiment": experiment, "row": row, "method": method,
            "policy": str(policy) if policy else m.policy, "objects": ran, "episodes_per_object": episodes,
            "seed": seed, "judge": judge, "summary": summary, "records": recs, "closure_records": closures}
