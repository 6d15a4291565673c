"""The physics judge's two worlds, ``arm`` and ``hand`` (:class:`karl.sim.grasp_physics.GraspPhysics`),
on the same closures: do they give the same verdicts, and what does each cost?

* :func:`compare_worlds` runs the env with ``judge = "physics"`` once per world on the same episodes
  (:func:`karl.bench.judge.run_judged`: same seed, same objects, same controller) and matches the
  closure logs by ``(object, episode, closure order within the episode)``.  Every episode gets its
  own env slot (``n_envs = episodes``), so an episode's inputs do not depend on how long the
  episodes before it in its slot lasted; they are identical in both runs up to the episode's first
  closure whose verdict (or post-closure physics) differs, after which the episode may go another
  way.  Its *first* closures therefore compare the two worlds on identical inputs; all matched
  closures are reported as well.
* :func:`session_step_cost` times one session step (a control period of physics) in both worlds,
  interleaved in one run on a scripted grasp (close, settle, hold), and reports the ratio: on a
  loaded machine absolute times drift, a ratio measured side by side much less.

``python -m karl.bench.judge_world [episodes] [objects] [controller …]`` prints both as JSON.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections import Counter, defaultdict
from collections.abc import Callable
from typing import Any

import numpy as np

from karl.bench.judge import make_controller, run_judged, wilson_interval
from karl.task.config import JUDGE_WORLDS, EnvConfig, load_env_config

#: One closure's key: (object, episode, closure order within the episode).
ClosureKey = tuple[str, int, int]


def keyed_closures(log: list[tuple]) -> dict[ClosureKey, tuple[bool, str]]:
    """``{(object, episode, order): (physics verdict, reason)}`` of closure-log entries
    ``(object, episode, kin_ok, phys_ok, reason)`` (in log order, which is each episode's closure order)."""
    order: Counter = Counter()
    out: dict[ClosureKey, tuple[bool, str]] = {}
    for obj, ep, _kin, phys, reason in log:
        k = (obj, int(ep), order[(obj, ep)])
        order[(obj, ep)] += 1
        out[k] = (bool(phys), reason or "?")
    return out


def verdict_agreement(arm: dict[ClosureKey, tuple[bool, str]],
                      hand: dict[ClosureKey, tuple[bool, str]]) -> dict[str, Any]:
    """Agreement of the two worlds' verdicts on the closures both logged: identical %, its 95 % Wilson
    interval (percent), the confusion (arm/hand pass or fail), the differing reasons, the same on the
    episodes' first closures, and the closures only one world logged."""
    both = sorted(set(arm) & set(hand))

    def summary(keys: list[ClosureKey]) -> dict[str, Any]:
        a = np.array([arm[k][0] for k in keys], bool)
        h = np.array([hand[k][0] for k in keys], bool)
        n, same = len(keys), int(np.sum(a == h))
        lo, hi = wilson_interval(same, n)
        return {
            "closures": n, "identical": same,
            "identical_pct": 100.0 * same / n if n else None,
            "identical_ci95_pct": [None if lo is None else 100.0 * lo, None if hi is None else 100.0 * hi],
            "confusion": {"arm_pass_hand_pass": int(np.sum(a & h)), "arm_pass_hand_fail": int(np.sum(a & ~h)),
                          "arm_fail_hand_pass": int(np.sum(~a & h)),
                          "arm_fail_hand_fail": int(np.sum(~a & ~h))},
            "arm_pass_pct": 100.0 * float(a.mean()) if n else None,
            "hand_pass_pct": 100.0 * float(h.mean()) if n else None,
            "identical_reason": int(sum(arm[k][1] == hand[k][1] for k in keys)),
        }

    out = summary(both)
    out["first_closures"] = summary([k for k in both if k[2] == 0])
    out["differing"] = dict(Counter(f"{arm[k][1]} -> {hand[k][1]}" for k in both
                                    if arm[k][0] != hand[k][0]).most_common())
    out["differing_closures"] = [list(k) for k in both if arm[k][0] != hand[k][0]]
    out["only_arm"] = len(set(arm) - set(hand))
    out["only_hand"] = len(set(hand) - set(arm))
    return out


def _session_ms(run: dict[str, Any]) -> float:
    """ms of physics per session step (``advance`` and ``begin`` together) of a :func:`run_judged` result."""
    p = run["physics"]
    return 1e3 * (p["advance_s"] + p["begin_s"]) / max(p["session_steps"], 1)


def compare_worlds(objects: str = "builtin", controller: str = "pbvs", episodes: int = 20, *, seed: int = 0,
                   cfg: EnvConfig | None = None,
                   on_progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Arm vs hand world on the same ``episodes`` episodes per object (module docstring).

    Args:
        objects: an object name or a set (:func:`karl.objects.sets.resolve_objects`).
        controller: ``"pbvs"`` or ``"policy"`` (the shipped KARL policy, :func:`make_controller`).
        episodes: episodes per object, each in its own env slot.
        seed: episode seed (both worlds).
        cfg: env config (``judge`` and ``judge_world`` are set here); ``env.toml`` when None.
    Returns:
        Conditions, verdict agreement (pooled and per object), success rates and physics cost per world.
    """
    from karl.objects.sets import resolve_objects

    names = resolve_objects(objects)
    ctrl, base, desc = make_controller(controller, cfg or load_env_config())
    t0 = time.perf_counter()
    keyed: dict[str, dict] = {w: {} for w in JUDGE_WORLDS}
    per_object: dict[str, Any] = {}
    runs: dict[str, list[dict]] = defaultdict(list)
    for name in names:
        res = {}
        for world in JUDGE_WORLDS:
            if on_progress:
                on_progress(f"{name} / {world}")
            r = run_judged(ctrl, base.replace(object=name, judge="physics", judge_world=world), episodes,
                           n_envs=episodes, seed=seed)
            res[world] = keyed_closures(r.pop("closure_log"))
            keyed[world].update(res[world])
            runs[world].append(r)
        per_object[name] = {
            **verdict_agreement(res["arm"], res["hand"]),
            "success_pct": {w: runs[w][-1]["success_pct"] for w in JUDGE_WORLDS},
            "physics_ms_per_session_step": {w: _session_ms(runs[w][-1]) for w in JUDGE_WORLDS},
        }
    pooled_ms = {}
    for w in JUDGE_WORLDS:
        p = [r["physics"] for r in runs[w]]
        steps = max(sum(x["session_steps"] for x in p), 1)
        pooled_ms[w] = 1e3 * sum(x["advance_s"] + x["begin_s"] for x in p) / steps
    return {
        "conditions": {"objects": names, "episodes_per_object": episodes, **desc, "seed": seed,
                       "n_envs": episodes, "control_hz": base.control_hz, "limit_profile": base.limit_profile,
                       "machine_cores": os.cpu_count(), "load1_at_start": round(os.getloadavg()[0], 2)},
        **verdict_agreement(keyed["arm"], keyed["hand"]),
        "success_pct": {w: float(np.mean([r["success_pct"] for r in runs[w]])) for w in JUDGE_WORLDS},
        "physics_ms_per_session_step": pooled_ms,
        "session_steps": {w: sum(r["physics"]["session_steps"] for r in runs[w]) for w in JUDGE_WORLDS},
        "per_object": per_object,
        "wall_s": time.perf_counter() - t0,
    }


def session_step_cost(objects: tuple[str, ...] = ("cylinder", "soda can", "cereal box"),
                      rates_hz: tuple[float, ...] = (10.0, 20.0), repeats: int = 8,
                      hold_s: float = 2.5) -> dict[str, Any]:
    """Thread CPU time and wall time of one session step, arm vs hand, interleaved (module docstring).

    A session per repeat and world: the arm on the object's first pool grasp (the test scene of
    ``tests/test_grasp_physics.py``: the object floating 25 cm above the table), ``hold_s`` s of closing and
    holding still at each control rate.  The worlds alternate order between repeats.  Reported per object
    and rate: the median session step of each world (ms) and the median and range of the per-repeat
    ratio hand / arm.
    """
    from karl.geometry import mat_to_quat
    from karl.sim.grasp_physics import GraspPhysics

    out: dict[str, Any] = {"conditions": {"repeats": repeats, "hold_s": hold_s, "clock": "thread CPU and wall",
                                          "machine_cores": os.cpu_count(),
                                          "load1_at_start": round(os.getloadavg()[0], 2)}}
    for name in objects:
        obj, q, T_wo = _scripted_grasp(name)
        worlds = {w: GraspPhysics(obj, world=w) for w in JUDGE_WORLDS}
        args = (np.zeros(6), T_wo[:3, 3], mat_to_quat(T_wo[:3, :3]), np.zeros(3), np.zeros(3))
        for hz in rates_hz:
            h = 1.0 / hz
            per: dict[tuple[str, str], list[float]] = defaultdict(list)
            for r in range(repeats):
                order = JUDGE_WORLDS if r % 2 == 0 else JUDGE_WORLDS[::-1]
                for w in order:
                    for clock_name, clock in (("cpu", time.thread_time), ("wall", time.perf_counter)):
                        s = worlds[w].begin(q, *args)
                        steps = []
                        for _ in range(int(round(hold_s * hz))):
                            t = clock()
                            s.advance(q, h, True)
                            steps.append(clock() - t)
                        per[(w, clock_name)].append(float(np.median(steps)))
            row = {}
            for clock_name in ("cpu", "wall"):
                a, hd = np.array(per[("arm", clock_name)]), np.array(per[("hand", clock_name)])
                ratio = hd / a
                row[clock_name] = {"arm_ms": 1e3 * float(np.median(a)), "hand_ms": 1e3 * float(np.median(hd)),
                                   "ratio_hand_over_arm": float(np.median(ratio)),
                                   "ratio_range": [float(ratio.min()), float(ratio.max())]}
            out[f"{name} @ {hz:g} Hz"] = row
    out["conditions"]["load1_at_end"] = round(os.getloadavg()[0], 2)
    return out


def _scripted_grasp(name: str):
    """``(object, arm joints rad on its first pool grasp, T_world_obj)``: the object floating at
    (0.55, 0, 0.25) m, a side grasp's approach turned to world +x; the arm reached by continuation IK
    from home (base at the origin of the world)."""
    from karl.geometry import (invert, make_T, mat_to_quat, quat_conj, quat_mul, quat_to_mat, quat_to_rotvec,
                               rotvec_to_quat)
    from karl.grasping import load_grasp_pool
    from karl.objects import find_object, load_object
    from karl.objects.spec import primitive_object
    from karl.sim.config import load_robot_config
    from karl.sim.kinematics import dh_fk, solve_ik
    from karl.sim.robot import gripper_geometry

    if name == "cylinder":
        obj = primitive_object("cylinder")
        T_og = obj.T_obj_grasp[0]
    else:
        obj = load_object(name)
        T_og = load_grasp_pool(find_object(name).grasps_file).T_obj_grasp[0]
    a = T_og[:3, 2]
    yaw = -np.arctan2(a[1], a[0]) if abs(a[2]) < 0.9 else 0.0
    T_wo = make_T(np.array([0.55, 0.0, 0.25]), quat_to_mat(rotvec_to_quat(np.array([0.0, 0.0, yaw]))))
    T_goal = T_wo @ T_og @ invert(make_T(gripper_geometry().tcp, np.eye(3)))
    q = np.array(load_robot_config().arm.home, float)
    T0 = dh_fk(q[None])[0]
    r0 = mat_to_quat(T0[:3, :3])
    rv = quat_to_rotvec(quat_mul(mat_to_quat(T_goal[:3, :3]), quat_conj(r0)))
    for k in range(1, 21):
        f = k / 20
        T = make_T(T0[:3, 3] + f * (T_goal[:3, 3] - T0[:3, 3]), quat_mul(rotvec_to_quat(f * rv), r0))
        q, _ = solve_ik(T, q, iters=100)
    return obj, q, T_wo


def main(argv: list[str]) -> None:
    """``[episodes] [objects] [controller …]``: :func:`compare_worlds` per controller and
    :func:`session_step_cost`, as JSON on stdout (progress on stderr)."""
    episodes = int(argv[0]) if argv else 20
    objects = argv[1] if len(argv) > 1 else "builtin"
    controllers = argv[2:] or ["pbvs", "policy"]
    out: dict[str, Any] = {"session_step_cost": session_step_cost()}
    for c in controllers:
        out[c] = compare_worlds(objects, c, episodes,
                                on_progress=lambda s, c=c: print(f"{c}: {s}", file=sys.stderr, flush=True))
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main(sys.argv[1:])
