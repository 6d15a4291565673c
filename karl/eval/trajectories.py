"""``karl eval trajectories DIR``: one physics-judged episode per trajectory file of a folder.

Every ``*.csv`` file of the folder (sorted by name, not recursive) is a trajectory
(:mod:`karl.sim.trajectory_file`) the object follows for a whole episode of the chosen stage's
distribution (default: the curriculum's last stage), with the policy's own method settings
(:func:`karl.eval.stage_eval.method_settings`).  All files are read and checked before the first
episode, so a bad file fails the command at once, in one line.  The object is :data:`DEFAULT_OBJECT`
unless named; with several (a name list or a set, ``--object``) every file runs once per object.  Episode keys are ``(seed, object index,
0)``: every file meets the same arm start and perception noise, so files compare on their motion.

The result (JSON-able) holds one record per (file, object) — outcome, time to grasp (s), closures,
peak TCP speed (m/s), the file's duration (s) — a summary per file (:func:`karl.eval.episodes.summarise`
over its objects), per object with several objects, and overall.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from karl.errors import KarlError
from karl.eval.episodes import EvalResult, policy_controller, run_episodes, summarise
from karl.task.outcomes import OUTCOME_NAMES

#: The object when none is named (``karl run``'s default; a stage's own object is a whole set).
DEFAULT_OBJECT = "soda can"


def trajectory_files(folder: str | Path) -> list[Path]:
    """The ``*.csv`` files of ``folder``, sorted by name (a missing or empty folder is an error)."""
    folder = Path(folder).expanduser()
    if not folder.is_dir():
        raise KarlError(f"trajectory folder not found: {folder}")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".csv" and p.is_file())
    if not files:
        raise KarlError(f"{folder} holds no trajectory files (*.csv with columns t,x,y,z,qw,qx,qy,qz)")
    return files


def evaluate_trajectories(
    folder: str | Path,
    *,
    objects: str | None = None,
    policy: Path | None = None,
    curriculum: str = "karl",
    stage: int | None = None,
    seed: int = 0,
    judge: str = "physics",
    on_progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Run the policy (default: the curriculum's shipped one) once per file and object; see the module docstring."""
    from karl.control.curriculum import load_curriculum
    from karl.control.policy import KarlPolicy
    from karl.eval.stage_eval import default_policy_path, method_settings
    from karl.objects import load_object
    from karl.objects.sets import resolve_objects
    from karl.sim.trajectory_file import check_clearance, load_trajectory

    files = trajectory_files(folder)
    trajs = [load_trajectory(f) for f in files]  # every file checked before any episode
    cur = load_curriculum(curriculum)
    st = cur.stage(len(cur.stages) - 1 if stage is None else stage)
    path = Path(policy) if policy else default_policy_path(curriculum)
    pol = KarlPolicy.load(path)
    cfg = method_settings(st.env_config(), pol.meta, pol.obs_layout).replace(judge=judge)
    names = resolve_objects(objects or DEFAULT_OBJECT)
    for name in names:
        spec = load_object(name)
        for traj in trajs:
            check_clearance(traj, spec.rest_height, spec.name)
    records: list[dict[str, Any]] = []
    results: dict[tuple[int, int], EvalResult] = {}
    total, done = len(files) * len(names), 0
    for j, name in enumerate(names):
        for i, (f, traj) in enumerate(zip(files, trajs)):
            res = run_episodes(policy_controller(pol), cfg.replace(object=name, trajectory=str(f)), 1, n_envs=1,
                               seed=seed, row=j, reward_weights=st.reward)
            results[i, j] = res
            ttg = float(res.times_to_grasp[0])
            records.append({
                "file": f.name, "object": res.conditions["object"], "outcome": OUTCOME_NAMES[int(res.outcome_codes[0])],
                "time_to_grasp_s": None if np.isnan(ttg) else ttg, "closures": int(res.closures[0]),
                "peak_tcp_speed_m_s": float(res.peak_tcp_speed[0]), "trajectory_duration_s": traj.duration,
            })
            done += 1
            if on_progress:
                on_progress(done, total)
    every = EvalResult.concat([results[i, j] for j in range(len(names)) for i in range(len(files))])
    conditions = {**every.conditions, "objects": [r["object"] for r in records[:: len(files)]]}
    for key in ("object", "motions", "trajectory"):
        conditions.pop(key, None)
    out: dict[str, Any] = {
        "folder": str(folder), "files": len(files), "curriculum": curriculum, "stage": st.index, "policy": str(path),
        "seed": seed, "judge": judge, "conditions": conditions, "episodes": records,
        "per_file": {f.name: summarise(EvalResult.concat([results[i, j] for j in range(len(names))]))
                     for i, f in enumerate(files)},
        "overall": summarise(every),
    }
    if len(names) > 1:
        out["per_object"] = {conditions["objects"][j]: summarise(EvalResult.concat(
            [results[i, j] for i in range(len(files))])) for j in range(len(names))}
    return out
