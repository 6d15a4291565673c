"""The live control loop on a :class:`~karl.robot.safety.SafeRobot` and a :class:`~karl.robot.camera.Camera`.

Each control period Δt (``1 / control_hz`` of the policy's training):

1. read the joint state, the gripper's opening and the newest camera frame;
2. :meth:`LiveAgent.step <karl.robot.agent.LiveAgent.step>`: perception → EKF → policy → command;
3. the safety layer decides (and, unless this is a dry run, sends) the joint-velocity command; the
   gripper command follows;
4. record the step (``--record``), then sleep until the next period (the simulated world advances).

The session ends when the grasp event is done (held after the lift), the safety layer latched a fault,
the object was not registered within ``detect_timeout_s``, or after ``max_time_s``; the arm is stopped
on every way out, exceptions and Ctrl-C included.

:func:`run_live` builds everything from names (what ``karl run --backend …`` calls).
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from karl.errors import KarlError
from karl.robot.agent import GRIPPER_CLOSE, GRIPPER_OPEN, PHASES, LiveAgent
from karl.robot.camera import Camera
from karl.robot.record import STATUSES, SessionRecorder
from karl.robot.safety import RULES, SafeRobot, require_safe

log = logging.getLogger(__name__)

#: Session outcomes.
OUTCOMES = ("grasped", "timeout", "fault", "not_detected", "interrupted")


def step_row(t: float, q, qd, width: float, frame, step, verdict) -> dict[str, Any]:
    """The per-step record of :data:`karl.robot.record.STEP_FIELDS` for one control step."""
    return {
        "t": t,
        "q": q,
        "qd": qd,
        "gripper_width": width,
        "frame_t": frame.t,
        "action": step.action,
        "cmd_qd": step.qd,
        "cmd_gripper": step.gripper,
        "phase": PHASES.index(step.phase),
        "status": STATUSES.index(step.status) if step.status in STATUSES else -1,
        "has_pose": step.has_pose,
        "pose_age_s": step.pose_age_s,
        "safe_t": verdict.t,
        "safe_q": verdict.q,
        "safe_qd": verdict.qd,
        "safe_rule": -1 if verdict.rule is None else RULES.index(verdict.rule),
        "sent": verdict.sent,
    }


def run_session(
    robot: SafeRobot,
    camera: Camera,
    agent: LiveAgent,
    *,
    max_time_s: float,
    detect_timeout_s: float = 5.0,
    recorder: SessionRecorder | None = None,
    on_step: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Run the loop (module docstring); returns the summary."""
    robot = require_safe(robot)
    period = robot.period_s
    max_steps = round(max_time_s / period)
    t0 = robot.time()
    t_next = t0
    outcome, k = "timeout", 0
    status: Counter[str] = Counter()
    sent = 0
    wall0 = time.perf_counter()
    agent_ms: list[float] = []
    try:
        for k in range(1, max_steps + 1):
            state = robot.joint_state()
            width = robot.gripper_width()
            frame = camera.read()
            w0 = time.perf_counter()
            step = agent.step(state.t, state.q, state.qd, width, frame)
            agent_ms.append((time.perf_counter() - w0) * 1e3)
            verdict = robot.command_joint_velocity(
                step.qd, pose_age_s=step.pose_age_s if agent.registered else None
            )
            if step.gripper == GRIPPER_CLOSE:
                robot.gripper_close()
            elif step.gripper == GRIPPER_OPEN:
                robot.gripper_open()
            sent += verdict.sent
            status[step.status] += 1
            if robot.dry_run:
                log.info(
                    "dry run t=%.3f s: would send qd=%s rad/s%s, gripper %s (%s, %s)",
                    state.t - t0,
                    np.array2string(verdict.qd, precision=3, suppress_small=True),
                    f" [stopped: {verdict.rule}]" if verdict.rule else "",
                    {GRIPPER_CLOSE: "close", GRIPPER_OPEN: "open"}.get(step.gripper, "keep"),
                    step.phase,
                    step.status,
                )
            if recorder is not None:
                recorder.add(step_row(state.t, state.q, state.qd, width, frame, step, verdict), frame)
            if on_step is not None:
                on_step(k, max_steps)
            if step.done:
                outcome = "grasped"
                break
            if robot.fault is not None:
                outcome = "fault"
                break
            if not agent.registered and state.t - t0 >= detect_timeout_s:
                outcome = "not_detected"
                break
            t_next += period
            robot.sleep_until(t_next)
    except KeyboardInterrupt:
        outcome = "interrupted"
    finally:
        robot.stop()
    return {
        "outcome": outcome,
        "steps": k,
        "session_time_s": robot.time() - t0,
        "wall_s": time.perf_counter() - wall0,
        "backend": robot.backend,
        "dry_run": robot.dry_run,
        "commands_sent": sent,
        "fault": robot.fault,
        "safety_stops": {r: n for r, n in robot.stops.items() if n},
        "perception_status": dict(status),
        "closures": agent.closures,
        "premature_grasps": agent.premature,
        "final_phase": agent.phase,
        "final_dist_m": None if not np.isfinite(agent.dist[0]) else float(agent.dist[0]),
        "agent_ms_median": float(np.median(agent_ms)) if agent_ms else None,
        "control_hz": 1.0 / period,
    }


# ----------------------------------------------------------------------------- building a session
def build_agent(meta: dict[str, Any], act=None) -> LiveAgent:
    """The agent a session header describes (live and in replay the same way); ``act`` = the controller
    when already loaded, else it is loaded from ``meta["controller"]``."""
    from karl.config import from_dict
    from karl.grasping import load_target
    from karl.robot.agent import make_perception
    from karl.task.config import EnvConfig

    obj = load_target(meta["object"])
    if act is None:
        from karl.pipeline.run import _controller

        ctl = meta["controller"]
        name, act, _ = _controller(ctl["requested"], Path(ctl["policy"]) if ctl.get("policy") else None)
        if name != ctl["name"]:
            raise KarlError(f"the session ran controller {ctl['name']!r}, here it resolves to {name!r}")
    cfg = from_dict(EnvConfig, meta["env"], "session env")
    # sessions recorded before the sensor mask was the live default used the segmentation
    default_mask = "gt" if meta["camera"].get("segmentation_targets") is not None else "sensor"
    mask = meta.get("perception", {}).get("mask", default_mask)
    return LiveAgent(
        obj,
        meta["request"],
        make_perception(obj, meta["camera"], mask=mask),
        act,
        cfg,
        np.asarray(meta["camera"]["T_flange_cam"], float),
    )


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def session_meta(
    request: str,
    object_name: str,
    controller: tuple[str, str],
    policy_path: Path | None,
    cfg,
    camera: Camera,
    robot: SafeRobot | None = None,
    extra: dict[str, Any] | None = None,
    mask: str = "sensor",
) -> dict[str, Any]:
    """The JSON header of a session: everything :func:`build_agent` and replay need, plus the configs.

    ``controller`` = (requested name, resolved name); ``robot`` None leaves out the robot and safety parts;
    ``mask``: the perception's mask source (:data:`karl.robot.agent.LIVE_MASKS`).
    """
    import datetime

    import karl

    requested, name = controller
    ctl: dict[str, Any] = {"requested": requested, "name": name, "policy": None}
    if name == "policy":
        from karl.assets import policy_path as shipped
        from karl.control.policy import read_policy_file

        p = Path(policy_path) if policy_path else shipped("karl")
        ctl.update(
            policy=str(p.resolve()), policy_sha256=_sha256(p), policy_meta=read_policy_file(p).get("meta", {})
        )
    cam: dict[str, Any] = {
        "backend": getattr(camera, "name", type(camera).__name__),
        "intrinsics": camera.intrinsics.as_dict(),
        "T_flange_cam": np.asarray(camera.T_flange_cam).tolist(),
    }
    targets = getattr(camera, "segmentation_targets", None)
    if targets is not None:
        cam["segmentation_targets"] = {k: np.asarray(v).tolist() for k, v in targets.items()}
    meta: dict[str, Any] = {
        "karl_version": karl.__version__,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "request": request,
        "object": object_name,
        "controller": ctl,
        "env": dataclasses.asdict(cfg),
        "camera": cam,
        "perception": {"mask": mask},
        "agent": {"phases": list(PHASES), "statuses": list(STATUSES)},
    }
    if robot is not None:
        meta["robot"] = {"backend": robot.backend, "dry_run": robot.dry_run, "period_s": robot.period_s}
        meta["safety"] = {**robot.cfg.as_dict(), "rules": list(RULES)}
    return {**meta, **(extra or {})}


def run_live(
    request: str = "soda can",
    *,
    backend: str = "sim",
    camera: str = "sim",
    host: str | None = None,
    dry_run: bool = False,
    record: Path | None = None,
    controller: str = "auto",
    policy_path: Path | None = None,
    motion: str = "linear",
    scene: str = "simple",
    workspace: str = "W_EARL",
    seed: int = 0,
    max_time: float = 35.0,
    limit_profile: str | None = None,
    safety_config: Path | None = None,
    camera_config: Path | None = None,
    sim_image: tuple[int, int] | None = None,
    mask: str = "sensor",
    on_step: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """One live session: open the backends, build the agent, run the loop, close everything.

    ``backend``/``camera``: ``sim`` (a :class:`~karl.robot.sim.SimWorld` with the object moving by
    ``motion`` in ``workspace``, keyed by ``seed``) or ``rtde``/``realsense`` (``host``: the UR's address).
    ``dry_run``: decide and log, never move.  ``record``: write a session file (also when the session
    fails: then its summary holds the error).  ``limit_profile`` overrides the safety config's.
    ``sim_image``: (width, height) of the simulated camera.  ``mask``: ``sensor`` (perception without
    ground truth: the default, and the only one a real camera has) or ``gt`` (the simulated camera's
    segmentation, for comparison).
    """
    from karl.grasping import load_target
    from karl.perception.language import known_objects, resolve_target
    from karl.pipeline.run import _controller
    from karl.robot.backends import check_extras, open_camera, open_robot
    from karl.robot.safety import load_safety_config
    from karl.task.config import load_env_config

    if (backend == "sim") != (camera == "sim"):
        raise KarlError("the simulated robot and camera go together: --backend sim with --camera sim")
    from karl.robot.agent import LIVE_MASKS

    if mask not in LIVE_MASKS:
        from karl.errors import UnknownNameError

        raise UnknownNameError("mask source", mask, LIVE_MASKS)
    if mask == "gt" and camera != "sim":
        raise KarlError("--mask gt needs the simulated camera's segmentation: use --mask sensor with a real camera")
    check_extras(backend, camera)
    safety = load_safety_config(Path(safety_config) if safety_config else None)
    if limit_profile is not None:
        safety = safety.replace(limit_profile=limit_profile)
    object_name = resolve_target(request, known_objects())
    obj = load_target(object_name)
    ctl_name, act, method = _controller(controller, policy_path)
    cfg = method(
        load_env_config().replace(
            object=object_name,
            scene=scene,
            workspace=workspace,
            episode_time=max_time,
            limit_profile=safety.limit_profile,
            start="home",
            object_start="near",
        )
    ).replace(lost_control="look_at")  # look for a lost object as KARL is evaluated (docs/task.md)
    world = None
    cam_opts: dict[str, Any] = {}
    if backend == "sim":
        from karl.robot.sim import SimWorld

        world = SimWorld(obj, scene=scene, motion=motion, workspace=workspace, seed=seed)
        if sim_image is not None:
            cam_opts = {"width": sim_image[0], "height": sim_image[1]}
    robot = open_robot(backend, period_s=cfg.dt, host=host, world=world, safety=safety, dry_run=dry_run)
    cam = recorder = agent = None
    summary: dict[str, Any] = {"outcome": "error"}
    try:
        cam = open_camera(camera, world=world, camera_config=camera_config, **cam_opts)
        meta = session_meta(
            request,
            object_name,
            (controller, ctl_name),
            policy_path,
            cfg,
            cam,
            robot,
            {
                "backend": {"robot": backend, "camera": camera, "host": host},
                "sim": {"seed": seed, "motion": motion, "scene": scene, "workspace": workspace}
                if world is not None
                else None,
            },
            mask=mask,
        )
        agent = build_agent(meta, act)
        if record is not None:
            recorder = SessionRecorder(record, meta)
        summary = run_session(robot, cam, agent, max_time_s=max_time, recorder=recorder, on_step=on_step)
        summary.update(
            request=request,
            object=object_name,
            controller=ctl_name,
            camera=camera,
            limit_profile=safety.limit_profile,
        )
        if world is not None:
            summary["sim_true_tcp_obj_m"] = float(
                np.linalg.norm(agent.T_world_tcp()[0, :3, 3] - world.T_world_obj[:3, 3])
            )
    except Exception as e:
        summary = {**summary, "error": f"{type(e).__name__}: {e}"}
        raise
    finally:
        robot.close()
        if cam is not None:
            cam.close()
        if agent is not None and hasattr(agent.perception, "close"):
            agent.perception.close()
        if recorder is not None:
            summary["record"] = str(recorder.close(summary))
    return summary
