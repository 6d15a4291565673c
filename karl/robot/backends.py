"""Opening backends by name: :func:`open_robot` (always behind the safety layer) and :func:`open_camera`.

=============  ===========================================  ==========================================
name           what                                         needs
=============  ===========================================  ==========================================
``sim``        :mod:`karl.robot.sim` (robot and camera)     nothing (the default)
``rtde``       :mod:`karl.robot.rtde` (UR5e + 2F-85)        ``ur_rtde`` (``karl[real]``), ``--host``
``realsense``  :mod:`karl.robot.realsense` (L515, D4xx)     ``pyrealsense2`` (``karl[real]``)
=============  ===========================================  ==========================================

The simulated robot and camera share one :class:`~karl.robot.sim.SimWorld`; pass it to both.
"""

from __future__ import annotations

from pathlib import Path

from karl.errors import KarlError, UnknownNameError
from karl.robot.camera import Camera
from karl.robot.safety import SafeRobot, SafetyConfig, load_safety_config

ROBOT_BACKENDS = ("sim", "rtde")
CAMERA_BACKENDS = ("sim", "realsense")
#: The Python module each hardware backend imports, and its pip package.
_EXTRAS = {"rtde": ("rtde_receive", "ur_rtde"), "realsense": ("pyrealsense2", "pyrealsense2")}


def check_extras(*backends: str) -> None:
    """Fail in one line naming every missing package of ``backends`` (before any device is opened)."""
    import importlib.util

    missing = []
    for b in backends:
        if b in _EXTRAS:
            module, package = _EXTRAS[b]
            if importlib.util.find_spec(module) is None:
                missing.append(f"{package} (the {b} backend)")
    if missing:
        from karl.errors import MissingExtraError

        raise MissingExtraError(
            f"not installed: {', '.join(missing)}; install the real-robot extra: pip install 'karl[real]'"
        )


def open_robot(
    backend: str = "sim",
    *,
    period_s: float,
    host: str | None = None,
    world=None,
    safety: SafetyConfig | Path | None = None,
    dry_run: bool = False,
    require_pose: bool = True,
    gripper: bool = True,
) -> SafeRobot:
    """The robot ``backend`` behind :class:`~karl.robot.safety.SafeRobot`.

    Args:
        backend: ``sim`` or ``rtde``.
        period_s: the control loop's period (s): the safety layer's Δt and deadline.
        host: the UR controller's IP address (``rtde``).
        world: the :class:`~karl.robot.sim.SimWorld` (``sim``; a fresh default one when None).
        safety: safety config or its path (``safety.toml`` when None).
        dry_run: decide but never send commands; ``rtde`` then opens read-only.
        require_pose: the stale-pose rule applies (off for calibration moves).
        gripper: connect the gripper (``rtde``).
    """
    if backend not in ROBOT_BACKENDS:
        raise UnknownNameError("robot backend", backend, ROBOT_BACKENDS)
    cfg = safety if isinstance(safety, SafetyConfig) else load_safety_config(Path(safety) if safety else None)
    if backend == "sim":
        from karl.robot.sim import SimRobot, SimWorld

        robot = SimRobot(world if world is not None else SimWorld())
    else:
        if not host:
            raise KarlError("the rtde backend needs the UR controller's address: --host IP")
        from karl.robot.rtde import RtdeRobot
        from karl.sim.config import load_robot_config

        accel = max(load_robot_config().limits(cfg.limit_profile).joint_acceleration)
        robot = RtdeRobot(
            host,
            read_only=dry_run,
            acceleration=accel,
            deceleration=cfg.stop.joint_deceleration,
            gripper=gripper,
        )
    return SafeRobot(robot, cfg, period_s=period_s, dry_run=dry_run, require_pose=require_pose)


def open_camera(
    backend: str = "sim",
    *,
    world=None,
    camera_config: Path | None = None,
    need_mount: bool = True,
    **options,
) -> Camera:
    """The camera ``backend`` (``sim`` or ``realsense``).

    ``world``: the simulated cell (``sim``); ``camera_config``: the camera config whose ``[hand_eye]``
    mount a real camera uses (``camera.toml`` when None); ``need_mount``: fail now when a real camera has
    no calibrated mount (off for the calibration itself); ``options`` go to the backend's constructor.
    """
    if backend not in CAMERA_BACKENDS:
        raise UnknownNameError("camera backend", backend, CAMERA_BACKENDS)
    if backend == "sim":
        from karl.robot.sim import SimCamera, SimWorld

        return SimCamera(world if world is not None else SimWorld(), **options)
    from karl.robot.realsense import RealSenseCamera, _import_pyrealsense2
    from karl.sim.config import load_camera_config

    _import_pyrealsense2()  # a missing extra is reported before a missing calibration
    cc = load_camera_config(Path(camera_config) if camera_config else None)
    if need_mount and (cc.hand_eye is None or cc.hand_eye.camera == "sim"):
        raise KarlError(
            "the camera config has no [hand_eye] mount measured on this camera: run `karl calibrate "
            "hand-eye --backend rtde` first"
        )
    T = cc.hand_eye.T_flange_cam if cc.hand_eye is not None else None
    return RealSenseCamera(T, near=cc.near, far=cc.far, **options)
