"""``karl run``: one simulated episode of the eye-on-hand pipeline with video and summary.

Controller: the shipped KARL policy (``--controller policy``, default when present) or the
classical PBVS baseline (``--controller pbvs``).  Perception is the oracle (ground truth
with calibrated noise, visibility from the camera frustum and occlusion rays) with the EKF
bridging tracking loss, as in training; closures are confirmed in MuJoCo physics.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from karl.errors import KarlError
from karl.sim.batched_sim import OUTCOME_NAMES, BatchedSim
from karl.sim.env_config import load_env_config

ROBOTS = ("ur5e",)
CONTROLLERS = ("auto", "policy", "pbvs")


def run_episode(
    object_name: str = "cylinder",
    *,
    robot: str = "ur5e",
    controller: str = "auto",
    policy_path: Path | None = None,
    motion: str = "linear",
    scene: str = "simple",
    workspace: str = "W_EARL",
    seed: int = 0,
    out: Path | None = None,
    video: bool = True,
    max_time: float = 35.0,
    physics_check: bool = True,
    on_step: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Run one episode; writes ``out/summary.json`` (and ``out/rollout.mp4``)."""
    from karl.errors import UnknownNameError

    if robot not in ROBOTS:
        raise UnknownNameError("robot", robot, ROBOTS)
    if controller not in CONTROLLERS:
        raise UnknownNameError("controller", controller, CONTROLLERS)
    cfg = load_env_config().replace(
        object=object_name, motions={motion: 1.0}, scene=scene, workspace=workspace, episode_time=max_time,
        physics_check=physics_check, start="home",
    )
    sim = BatchedSim(1, cfg, seed=seed)
    ctl_name, act = _controller(controller, policy_path)
    renderer = None
    frames: list[np.ndarray] = []
    if video:
        from karl.pipeline.video import SceneRenderer

        renderer = SceneRenderer(sim.obj, scene)
    t0 = time.perf_counter()
    obs = sim._obs.copy()
    trace = []
    for k in range(cfg.max_steps):
        a = act(sim, obs)
        r = sim.step(a)
        obs = r.obs.copy()
        trace.append({"t": round((k + 1) * cfg.dt, 3), "dist": float(sim.dist[0]), "visible": bool(sim.visible[0])})
        if renderer is not None:
            frames.append(renderer.frame(sim.q[0], sim.motion.p_world_obj[0], sim.motion.q_world_obj[0], bool(sim.closed[0])))
        if on_step:
            on_step(k + 1, cfg.max_steps)
        if r.terminated[0] or r.truncated[0]:
            break
    summary = {
        "object": sim.obj.name, "robot": robot, "controller": ctl_name, "motion": motion, "scene": scene,
        "seed": seed, "outcome": OUTCOME_NAMES[int(sim.outcome[0])],
        "time_to_grasp_s": None if np.isnan(sim.time_to_grasp[0]) else float(sim.time_to_grasp[0]),
        "grasp_attempts": int(sim.attempts[0]) + int(sim.success[0]),
        "episode_time_s": len(trace) * cfg.dt, "frames_lost": int(sum(not t["visible"] for t in trace)),
        "final_dist_m": float(sim.dist[0]), "wall_s": time.perf_counter() - t0,
    }
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        if renderer is not None:
            from karl.pipeline.video import write_mp4

            write_mp4(out / "rollout.mp4", frames, fps=cfg.control_hz)
            summary["video"] = str(out / "rollout.mp4")
        (out / "summary.json").write_text(json.dumps({**summary, "trace": trace}, indent=2))
    if renderer is not None:
        renderer.close()
    return summary


def _controller(name: str, policy_path: Path | None):
    from karl.control.pbvs import PBVSController

    if name in ("auto", "policy"):
        try:
            from karl.assets import policy_path as shipped
            from karl.control.policy import KarlPolicy

            pol = KarlPolicy.load(policy_path or shipped("karl"))
            return "policy", lambda sim, obs: pol.act(obs)
        except KarlError:
            if name == "policy":
                raise
    pbvs = PBVSController()
    return "pbvs", lambda sim, obs: pbvs.act(sim)
