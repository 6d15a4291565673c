"""Where a policy's collisions happen: grasp phase, what touched, pose error to the grasp, speeds.

Runs a policy on a curriculum stage's distribution (the policy keeps its own method settings, as in
``karl eval stage``), ``episodes`` episodes per object of ``objects``, and describes each episode's
first collision at the step it happened:

* ``phase``: the grasp phase (``open`` = the approach, ``closing``, ``reopening``);
* ``geoms``: the robot geoms in disallowed contact (e.g. ``gripper_base_link_inertia_col0`` = the palm hull);
* ``offset_mm`` and ``turn_deg``: the TCP pose in the selected grasp's frame (x closing, z approach; mm)
  and its rotation from the grasp (degrees, not reduced by the object's symmetry);
* ``v_obj``, ``v_tcp``, ``toward_palm`` (m/s): object and TCP speeds, and the TCP–object closing speed
  along the approach axis (> 0: the object comes closer to the palm);
* ``spike``: a disruptive speed spike was on.

``python -m karl.bench.collisions [--policy FILE] [--curriculum karl] [--stage 5] [--judge kinematic]
[--episodes 50] [--objects builtin] [--seed 9000]`` prints JSON (``summary`` and ``collisions``).
"""

from __future__ import annotations

import argparse
import collections
import json
from pathlib import Path
from typing import Any

import numpy as np


def _robot_geoms_in_contact(sim, i: int) -> list[str]:
    """Names of the robot geoms in disallowed contact in env ``i``'s current kinematic state."""
    import mujoco

    g = sim._groups[int(sim.object_id[i])]
    qpos = np.tile(g.info.home_qpos, (g.rows.stop - g.rows.start, 1))
    sim._write_states(qpos, g)
    g.data.qpos[:] = qpos[i - g.rows.start]
    mujoco.mj_kinematics(g.model, g.data)
    mujoco.mj_collision(g.model, g.data)
    names = set()
    for c in range(g.data.ncon):
        a, b = int(g.data.contact.geom1[c]), int(g.data.contact.geom2[c])
        if (g.is_pad[a] and g.is_obj[b]) or (g.is_pad[b] and g.is_obj[a]):
            continue
        r = a if g.info.geom_is_robot[a] else b
        if g.info.geom_is_robot[r]:
            names.add(mujoco.mj_id2name(g.model, mujoco.mjtObj.mjOBJ_GEOM, r) or f"geom {r}")
    return sorted(names)


def _describe(sim, i: int, name: str, dt: float) -> dict[str, Any]:
    from karl.sim.collisions import COLLISION_KINDS
    from karl.task.grasp_event import PHASE_NAMES

    T_tcp = sim._frames(np.array([i]))[1][0]
    z = T_tcp[:3, 2]
    v_obj, v_tcp = sim.motion.v_world[i], sim._v_tcp[i]
    D = np.linalg.inv(sim.T_obj_target[i]) @ np.linalg.inv(sim.T_world_obj_true[i]) @ T_tcp
    turn = float(np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1))))
    return {
        "object": name, "t_s": float(sim.steps[i] * dt), "phase": PHASE_NAMES[int(sim.phase[i])],
        "phase_t_s": float(sim.phase_t[i]), "kind": COLLISION_KINDS[int(sim.collision_kind[i])],
        "geoms": _robot_geoms_in_contact(sim, i), "offset_mm": (1e3 * D[:3, 3]).round(1).tolist(), "turn_deg": turn,
        "v_obj": float(np.linalg.norm(v_obj)), "v_tcp": float(np.linalg.norm(v_tcp)),
        "toward_palm": float(-((v_obj - v_tcp) @ z)), "spike": bool(sim.motion.spike_on[i]),
        "closures": int(sim.closures[i]), "lost_s": float(sim.lost_time[i]),
    }


def collisions(policy: Path | None = None, *, curriculum: str = "karl", stage: int = 5, judge: str = "kinematic",
               episodes: int = 50, objects: str = "builtin", seed: int = 9000, n_envs: int = 64) -> dict[str, Any]:
    """Run ``episodes`` episodes per object and describe every episode's first collision (module docstring)."""
    from karl.control.curriculum import load_curriculum
    from karl.control.policy import KarlPolicy
    from karl.eval.episodes import policy_controller, run_episodes
    from karl.eval.stage_eval import default_policy_path, method_settings
    from karl.objects.sets import resolve_objects
    from karl.task.outcomes import OUTCOME_COLLISION, OUTCOME_NAMES

    st = load_curriculum(curriculum).stage(stage)
    path = Path(policy) if policy else default_policy_path(curriculum)
    pol = KarlPolicy.load(path)
    cfg = method_settings(st.env_config(), pol.meta, pol.obs_layout).replace(judge=judge)
    rows, outcomes = [], []
    for j, name in enumerate(resolve_objects(objects)):
        def finished(sim, idx, name=name) -> None:
            for i in idx.tolist():
                outcomes.append(OUTCOME_NAMES[int(sim.outcome[i])])
                if sim.outcome[i] == OUTCOME_COLLISION:
                    rows.append(_describe(sim, i, name, cfg.dt))

        run_episodes(policy_controller(pol), cfg.replace(object=name), episodes, n_envs=n_envs, seed=seed, row=j,
                     reward_weights=st.reward, on_finished=finished)
    counter = lambda key: dict(collections.Counter(r[key] for r in rows))  # noqa: E731
    turn = [r["turn_deg"] for r in rows if r["kind"] == "hand_object"]
    return {
        "policy": str(path), "curriculum": curriculum, "stage": stage, "judge": judge, "objects": objects,
        "seed": seed, "episodes_per_object": episodes,
        "summary": {
            "episodes": len(outcomes), "outcomes": dict(collections.Counter(outcomes)), "by_phase": counter("phase"),
            "by_kind": counter("kind"), "by_object": counter("object"),
            "by_geom": dict(collections.Counter(g for r in rows for g in r["geoms"])),
            "hand_object_turn_deg_p10_p50_p90": np.percentile(turn, [10, 50, 90]).tolist() if turn else None,
            "during_spike": sum(r["spike"] for r in rows),
        },
        "collisions": rows,
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy", type=Path, default=None)
    ap.add_argument("--curriculum", default="karl")
    ap.add_argument("--stage", type=int, default=5)
    ap.add_argument("--judge", default="kinematic", choices=("kinematic", "physics"))
    ap.add_argument("--episodes", type=int, default=50, help="episodes per object")
    ap.add_argument("--objects", default="builtin")
    ap.add_argument("--seed", type=int, default=9000)
    a = ap.parse_args(argv)
    print(json.dumps(collisions(a.policy, curriculum=a.curriculum, stage=a.stage, judge=a.judge,
                                episodes=a.episodes, objects=a.objects, seed=a.seed), indent=1))


if __name__ == "__main__":
    main()
