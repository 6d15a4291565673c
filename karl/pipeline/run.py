"""``karl run``: one simulated episode of the full eye-on-hand pipeline (Algorithm 1).

1. The request ("grab that coffee cup") is resolved to a registry object (language stage).
2. Every control step the wrist camera's depth + segmentation is rendered and the perception
   pipeline runs on it (``perception="rendered"``, the default): the target's mask from the
   sensor data (``mask="sensor"``, the default: table plane and robot removed from the depth, the
   cluster that fits the object kept; the segmentation only scores it) or from the segmentation
   buffer (``mask="gt"``), cold then
   frame-to-frame ICP pose tracking, seeded re-registration after a loss.  The EKF is updated
   with each pose and bridges the steps without one.  ``perception="oracle"`` uses the
   calibrated oracle instead (as in training and batched evaluation).
3. The controller (the shipped KARL policy, or the PBVS baseline) maps the observation to
   joint speeds and a gripper command, limited by the arm's motion-limit profile (``cell_safe``
   by default: TCP ≤ 0.25 m/s).  Each closure is an event judged in MuJoCo physics inside the
   episode (the fingers close while the arm keeps moving, then a 10 cm lift and a 1 s hold); a
   failed one reopens for another attempt.

The episode starts with the robot at home and the object in the camera's view (the initial
registration needs it), then moves with the chosen pattern.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Callable, Protocol, Sequence

import numpy as np

from karl.errors import KarlError
from karl.perception.rendered import MASK_SOURCES
from karl.task.env import OUTCOME_NAMES, BatchedEnv
from karl.task.config import LOST_CONTROLS, load_env_config

ROBOTS = ("ur5e",)
CONTROLLERS = ("auto", "policy", "pbvs")
PERCEPTION = ("rendered", "oracle")
#: Mask sources of the rendered perception: sensor data (the default) or the segmentation.
MASKS = MASK_SOURCES


class EpisodeObserver(Protocol):
    """Something that watches an episode (e.g. :class:`karl.pipeline.rerun_log.RerunRecorder`).

    ``start`` runs once after the initial registration (step 0), ``step`` after every control step
    ``k`` (1-based), ``finish`` with the summary.  ``perceive`` is the rendered-perception hook, or
    None with oracle perception.  Observers read the simulator; they must not change it.
    """

    def start(self, sim: BatchedEnv, perceive: Any) -> None: ...

    def step(self, k: int, sim: BatchedEnv, perceive: Any) -> None: ...

    def finish(self, summary: dict[str, Any]) -> None: ...


def run_episode(
    request: str = "cylinder",
    *,
    robot: str = "ur5e",
    perception: str = "rendered",
    mask: str = "sensor",
    controller: str = "auto",
    policy_path: Path | None = None,
    motion: str = "linear",
    scene: str = "simple",
    workspace: str = "W_EARL",
    seed: int = 0,
    out: Path | None = None,
    video: bool = True,
    max_time: float = 35.0,
    judge: str = "physics",
    limit_profile: str = "cell_safe",
    recovery_view: bool = False,
    lost_control: str = "look_at",
    on_step: Callable[[int, int], None] | None = None,
    rerun: Path | None = None,
    observers: Sequence[EpisodeObserver] = (),
    registry: Path | None = None,
    trajectory: Path | None = None,
    viewer: bool = False,
) -> dict[str, Any]:
    """Run one episode; writes ``out/summary.json`` (and ``out/rollout.mp4``).

    ``mask``: where the rendered perception's target mask comes from: ``sensor`` (depth and the
    robot model; the segmentation only scores it, ``mask_iou_median`` in the summary) or ``gt``
    (the renderer's segmentation, for comparison).

    ``registry``: the user object registry folder (default: see :func:`karl.objects.user_registry_dir`).

    ``rerun``: also log the episode to this Rerun recording (``.rrd``, needs the ``rerun`` extra).
    ``observers``: more :class:`EpisodeObserver` hooks.

    ``trajectory``: a trajectory file (CSV, :mod:`karl.sim.trajectory_file`) the object follows instead
    of ``motion`` (it starts where the file does, not near the camera).
    ``lost_control``: who moves the arm while the object is lost beyond the tracker's bridge: ``look_at``
    (default, as KARL is evaluated: the scripted servo that turns the wrist camera onto the EKF mean,
    ``docs/task.md``) or ``policy`` (the controller alone).
    ``viewer``: show the episode in MuJoCo's passive viewer (:mod:`karl.pipeline.viewer`; needs a display).
    """
    from karl.errors import UnknownNameError

    if robot not in ROBOTS:
        raise UnknownNameError("robot", robot, ROBOTS)
    if controller not in CONTROLLERS:
        raise UnknownNameError("controller", controller, CONTROLLERS)
    if perception not in PERCEPTION:
        raise UnknownNameError("perception", perception, PERCEPTION)
    if mask not in MASKS:
        raise UnknownNameError("mask source", mask, MASKS)
    if seed < 0:
        raise KarlError(f"seed must be ≥ 0 (got {seed})")
    if lost_control not in LOST_CONTROLS:
        raise UnknownNameError("lost control", lost_control, LOST_CONTROLS)
    if viewer:  # no display: one line now, not after the set-up
        from karl.pipeline.viewer import check_display

        check_display()
    if trajectory is not None:
        from karl.sim.trajectory_file import load_trajectory

        load_trajectory(trajectory)  # a bad file: one line, before any work
    from karl.grasping import load_target
    from karl.perception.language import known_objects, resolve_target

    object_name = resolve_target(request, known_objects(registry))
    target = load_target(object_name, registry)  # no pool, or one with no held grasp: one line, before any work
    observers = list(observers)
    if rerun is not None:  # before the long set-up: a missing extra fails at once
        from karl.pipeline.rerun_log import RerunRecorder

        observers.append(RerunRecorder(rerun, seed=seed))
    if viewer:
        from karl.pipeline.viewer import PassiveViewer

        observers.append(PassiveViewer())
    ctl_name, act, method = _controller(controller, policy_path)
    cfg = method(load_env_config().replace(
        object=object_name, motions={motion: 1.0}, scene=scene, workspace=workspace, episode_time=max_time,
        trajectory="" if trajectory is None else str(trajectory),
        judge=judge, start="home", object_start="near", limit_profile=limit_profile,
    ))
    cfg = cfg.replace(lost_control=lost_control)
    if recovery_view:
        cfg = cfg.replace(lost_target="view")
    sim = BatchedEnv(1, cfg, seed=seed, obj=target)
    perceive = None
    if perception == "rendered":
        from karl.pipeline.perception_loop import RenderedMeasurement

        perceive = RenderedMeasurement(sim.obj, request, scene, seed=seed, mask=mask)
        T0, ok = perceive(sim, sim.T_world_cam())  # initial detection + cold registration
        if not ok[0]:
            raise KarlError(f"could not find {request!r} in the first wrist-camera frame")
        sim.set_estimate(np.arange(1), T0)
    renderer = None
    frames: list[np.ndarray] = []
    if video:
        from karl.pipeline.video import SceneRenderer

        renderer = SceneRenderer(sim.obj, scene)
    if out is not None:  # before the episode, not after it
        try:
            Path(out).mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise KarlError(f"cannot create the output folder {out}: {e.strerror}") from None
    for o in observers:
        o.start(sim, perceive)
    t0 = time.perf_counter()
    obs = sim._obs.copy()
    trace = []
    for k in range(cfg.max_steps):
        a = act(sim, obs)
        r = sim.step(a, perceive)
        obs = r.obs.copy()
        trace.append({"t": round((k + 1) * cfg.dt, 3), "dist": float(sim.dist[0]), "visible": bool(sim.visible[0]),
                      "looking": bool(sim.looking[0])})
        if renderer is not None:
            frames.append(renderer.frame(sim.q[0], sim.motion.p_world_obj[0], sim.motion.q_world_obj[0], bool(sim.closed[0])))
        for o in observers:
            o.step(k + 1, sim, perceive)
        if on_step:
            on_step(k + 1, cfg.max_steps)
        if r.terminated[0] or r.truncated[0]:
            break
    summary = {
        "object": sim.obj.name, "robot": robot, "controller": ctl_name, "scene": scene,
        "motion": motion if trajectory is None else f"trajectory:{Path(trajectory).name}",
        "seed": seed, "outcome": OUTCOME_NAMES[int(sim.outcome[0])],
        "time_to_grasp_s": None if np.isnan(sim.time_to_grasp[0]) else float(sim.time_to_grasp[0]),
        "grasp_attempts": int(sim.closures[0]),
        "episode_time_s": len(trace) * cfg.dt, "frames_lost": int(sum(not t["visible"] for t in trace)),
        "lost_control": cfg.lost_control, "look_at_s": sum(t["looking"] for t in trace) * cfg.dt,
        "final_dist_m": float(sim.dist[0]), "wall_s": time.perf_counter() - t0, "perception": perception,
        "request": request, "control_hz": cfg.control_hz, "judge": cfg.judge, "limit_profile": cfg.limit_profile,
        "peak_tcp_speed_m_s": float(sim.peak_tcp_speed[0]), "closures": int(sim.closures[0]),
        "premature_grasps": int(sim.premature[0]),
    }
    if rerun is not None:
        summary["rerun"] = str(rerun)
    for o in observers:
        o.finish(summary)
    if perceive is not None:
        summary["perception_status"] = dict(perceive.status)
        summary["perception_ms_median"] = float(np.median(perceive.ms)) if perceive.ms else None
        summary["mask"] = perceive.mask
        summary["mask_iou_median"] = float(np.median(perceive.iou)) if perceive.iou else None
        perceive.close()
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
    """(name, act(sim, obs), method(cfg) → cfg with the controller's own settings)."""
    from karl.control.pbvs import PBVSController

    if name in ("auto", "policy"):
        try:
            from karl.assets import policy_path as shipped
            from karl.control.policy import KarlPolicy
            from karl.eval.stage_eval import method_settings

            pol = KarlPolicy.load(policy_path or shipped("karl"))
            return "policy", (lambda sim, obs: pol.act(obs)), (lambda cfg: method_settings(cfg, pol.meta,
                                                                                           pol.obs_layout))
        except KarlError:
            if name == "policy" or policy_path is not None:  # a file the user named must load
                raise
    pbvs = PBVSController()
    return "pbvs", (lambda sim, obs: pbvs.act(sim)), (lambda cfg: cfg)
