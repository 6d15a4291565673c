"""Typed, validated simulator configuration loaded from ``karl/config/*.toml``.

Units: metres, radians (degrees only where a field name says ``_deg``), seconds.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from karl.config import builtin_path, check_version, from_dict, read_toml
from karl.errors import ConfigError, UnknownNameError

SUPPORTED_VERSION = 1


@dataclass(frozen=True)
class ArmConfig:
    """UR5e joint limits (rad, rad/s, rad/s²), home pose (rad) and base position (m, world)."""

    lower: tuple[float, ...]
    upper: tuple[float, ...]
    velocity_limit: tuple[float, ...]
    command_scale: tuple[float, ...]
    acceleration_limit: tuple[float, ...]
    home: tuple[float, ...]
    base_pos: tuple[float, float, float]
    #: Name of the default motion-limit profile (a ``[limits.NAME]`` table), see :meth:`RobotConfig.limits`.
    limit_profile: str = "cell_safe"

    def validate(self) -> None:
        for name in ("lower", "upper", "velocity_limit", "command_scale", "acceleration_limit", "home"):
            if len(getattr(self, name)) != 6:
                raise ConfigError(f"arm.{name} needs 6 values (one per UR5e joint)")
        if any(lo >= hi for lo, hi in zip(self.lower, self.upper)):
            raise ConfigError("arm.lower must be below arm.upper for every joint")
        if any(v <= 0 for v in self.velocity_limit + self.acceleration_limit + self.command_scale):
            raise ConfigError("arm velocity/acceleration limits and command scales must be positive")


@dataclass(frozen=True)
class GripperConfig:
    """Robotiq 2F-85: stroke (m), closing speed (m/s), force limit (N), hold threshold (m)."""

    stroke: float
    speed: float
    force: float
    hold_min_opening: float

    def validate(self) -> None:
        if not 0 < self.stroke <= 0.2 or self.speed <= 0 or self.force <= 0:
            raise ConfigError("gripper stroke/speed/force must be positive (stroke ≤ 0.2 m)")
        if not 0 <= self.hold_min_opening < self.stroke:
            raise ConfigError("gripper.hold_min_opening must be in [0, stroke) m")


#: Values of ``[grasp_judge] finger_stall``.
FINGER_STALL_RULES = ("push", "hold")


def recorded_finger_stall(judge: str | None, record: Mapping[str, Any]) -> str | None:
    """The finger-stall rule a result was measured with: the ``finger_stall`` its record (a table's
    ``conditions``, a ``run.json``) gives, else ``"push"`` for the physics judge (results began to record the
    rule when its default became ``"hold"``; before, every physics judge pushed); None for another judge."""
    if judge != "physics":
        return None
    return record.get("finger_stall") or "push"


@dataclass(frozen=True)
class GraspJudgeConfig:
    """``robot.toml [grasp_judge]``: the in-episode grasp test (reference facts §8 "success test").

    Used by :func:`karl.sim.grasp_physics.judge_hold` (the env's physics judge) and :class:`karl.sim.physics.PhysicsGraspCheck`.

    Attributes:
        lift_height: m the TCP is lifted (scripted) once the fingers have closed.
        min_rise: m the object must have risen above its height when closing began.
        hold_time: s the lifted object is held before it is judged.
        max_start_penetration: m a finger may sink into the object when the grasp begins; deeper
            means the fingers began inside the object (pads on a side wider than the stroke, a
            large offset along the closing axis), which no real gripper reaches, so whatever
            MuJoCo's penetration recovery does next is no grasp.
        finger_stall: what a finger servo does while the carried object stops its pad, before both
            pads touch (:class:`karl.sim.grasp_physics.GraspPhysics`, :data:`FINGER_STALL_RULES`):
            ``"push"`` keeps ramping its target (the servo winds up to the force limit against the
            carried object and kicks it when it is released), ``"hold"`` holds the target while its pad
            touches, so the grip force builds from the moment both pads touch.
    """

    lift_height: float
    min_rise: float
    hold_time: float
    max_start_penetration: float
    finger_stall: str = "hold"

    def validate(self) -> None:
        if not 0 < self.lift_height <= 0.5:
            raise ConfigError("grasp_judge.lift_height must be in (0, 0.5] m")
        if not 0 < self.min_rise <= self.lift_height:
            raise ConfigError("grasp_judge.min_rise must be in (0, lift_height] m")
        if not 0 <= self.hold_time <= 10:
            raise ConfigError("grasp_judge.hold_time must be in [0, 10] s")
        if not 0 < self.max_start_penetration <= 0.05:
            raise ConfigError("grasp_judge.max_start_penetration must be in (0, 0.05] m")
        if self.finger_stall not in FINGER_STALL_RULES:
            raise ConfigError(f"grasp_judge.finger_stall must be one of {', '.join(FINGER_STALL_RULES)}, "
                              f"not {self.finger_stall!r}")


@dataclass(frozen=True)
class LimitProfile:
    """One motion-limit profile (``robot.toml [limits.NAME]``), applied by
    :func:`karl.sim.limits.limit_joint_velocity`.

    ``tcp_speed`` (m/s): bound on the TCP's linear speed in the base frame;
    ``joint_speed`` (6,) rad/s: bound on each joint's speed (also the scale of the policy's
    joint-speed action in [-1, 1]); ``joint_acceleration`` (6,) rad/s²: bound on each joint's
    speed change per second.
    """

    name: str
    description: str
    tcp_speed: float
    joint_speed: tuple[float, ...]
    joint_acceleration: tuple[float, ...]

    def validate(self) -> None:
        for f in ("joint_speed", "joint_acceleration"):
            v = getattr(self, f)
            if len(v) != 6:
                raise ConfigError(f"limits.{self.name}.{f} needs 6 values (one per UR5e joint)")
            if any(not (x > 0 and np.isfinite(x)) for x in v):
                raise ConfigError(f"limits.{self.name}.{f} must be positive and finite")
        if not (self.tcp_speed > 0 and np.isfinite(self.tcp_speed)):
            raise ConfigError(f"limits.{self.name}.tcp_speed must be positive and finite")


@dataclass(frozen=True)
class RobotConfig:
    """``robot.toml``: the arm, its motion-limit profiles and the gripper."""

    version: int
    arm: ArmConfig
    gripper: GripperConfig
    #: The in-episode grasp test (``[grasp_judge]``).
    grasp_judge: GraspJudgeConfig
    #: Named motion-limit profiles (``[limits.NAME]``); :meth:`limits` picks one.
    profiles: dict[str, LimitProfile] = field(default_factory=dict)

    def validate(self) -> None:
        if not self.profiles:
            raise ConfigError("robot config needs at least one [limits.NAME] motion-limit profile")
        if self.arm.limit_profile not in self.profiles:
            raise ConfigError(
                f"arm.limit_profile {self.arm.limit_profile!r} is not a [limits.*] profile; "
                f"known: {', '.join(sorted(self.profiles))}"
            )
        for p in self.profiles.values():
            if any(v > hw + 1e-9 for v, hw in zip(p.joint_speed, self.arm.velocity_limit)):
                raise ConfigError(f"limits.{p.name}.joint_speed exceeds arm.velocity_limit")

    @property
    def limit_names(self) -> tuple[str, ...]:
        return tuple(sorted(self.profiles))

    def limits(self, name: str | None = None) -> LimitProfile:
        """Motion-limit profile ``name`` (``arm.limit_profile`` when None); an unknown name is an
        :class:`~karl.errors.UnknownNameError` listing the known ones."""
        name = self.arm.limit_profile if name is None else name
        if name not in self.profiles:
            raise UnknownNameError("limit profile", name, self.profiles)
        return self.profiles[name]


@dataclass(frozen=True)
class DepthNoiseConfig:
    """Depth noise: σ(z) = base + quad·z² (m); edge pixels dropped with probability ``edge_dropout``."""

    enabled: bool
    base: float
    quad: float
    edge_dropout: float
    edge_jump: float


@dataclass(frozen=True)
class HandEyeConfig:
    """``camera.toml [hand_eye]``: the camera mount measured by ``karl calibrate hand-eye``.

    ``T_flange_cam`` = (``t_flange_cam`` m, ``q_flange_cam`` wxyz): the camera's optical frame (OpenCV
    axes) in the flange (``tool0``) frame.  The simulated camera keeps its modelled mount
    (``mount_pos``, ``tilt_deg``); the real-robot backends use this one.
    """

    t_flange_cam: tuple[float, float, float]
    q_flange_cam: tuple[float, float, float, float]
    #: ``cv2.calibrateHandEye`` method (``tsai``, ``park``, ``horaud``, ``andreff``, ``daniilidis``).
    method: str
    #: Board views used.
    poses: int
    #: Consistency of the solution over the views (board position / orientation spread in the base frame).
    residual_mm: float
    residual_deg: float
    #: Where it was measured (``sim`` or the camera model) and when (ISO 8601).
    camera: str = ""
    date: str = ""

    def validate(self) -> None:
        n = float(np.linalg.norm(self.q_flange_cam))
        if abs(n - 1.0) > 1e-3:
            raise ConfigError(f"hand_eye.q_flange_cam must be a unit quaternion (norm {n:.4f})")
        if float(np.linalg.norm(self.t_flange_cam)) > 0.5:
            raise ConfigError("hand_eye.t_flange_cam is more than 0.5 m from the flange")

    @property
    def T_flange_cam(self) -> np.ndarray:
        """(4, 4) mount."""
        from karl.geometry import make_T

        return make_T(np.asarray(self.t_flange_cam), np.asarray(self.q_flange_cam))


@dataclass(frozen=True)
class CameraConfig:
    """Wrist camera: image size (px), vertical FoV (deg), depth range (m), rate (Hz), mount."""

    version: int
    width: int
    height: int
    fovy_deg: float
    near: float
    far: float
    rate_hz: float
    mount_pos: tuple[float, float, float]
    tilt_deg: float
    min_visible_fraction: float
    depth_noise: DepthNoiseConfig
    #: Measured mount of the real camera (``[hand_eye]``), None until calibrated.
    hand_eye: HandEyeConfig | None = None

    def validate(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ConfigError("camera width/height must be positive")
        if not 0 < self.near < self.far:
            raise ConfigError("camera needs 0 < near < far")
        if not 0 < self.fovy_deg < 180:
            raise ConfigError("camera fovy_deg must be in (0, 180)")

    @property
    def fy(self) -> float:
        """Focal length (px) for the vertical FoV."""
        return 0.5 * self.height / np.tan(np.deg2rad(self.fovy_deg) / 2)

    @property
    def fx(self) -> float:
        """Square pixels: fx = fy."""
        return self.fy

    @property
    def K(self) -> np.ndarray:
        """3x3 pinhole intrinsics in the OpenCV convention (x right, y down, z forward)."""
        return np.array([[self.fx, 0, (self.width - 1) / 2], [0, self.fy, (self.height - 1) / 2], [0, 0, 1.0]])

    @property
    def fovx_deg(self) -> float:
        return float(np.rad2deg(2 * np.arctan(0.5 * self.width / self.fx)))


@dataclass(frozen=True)
class Workspace:
    """Axis-aligned box (world frame, m) for the object's reference point."""

    name: str
    lower: tuple[float, float, float]
    upper: tuple[float, float, float]
    description: str = ""

    def validate(self) -> None:
        if any(lo >= hi for lo, hi in zip(self.lower, self.upper)):
            raise ConfigError(f"workspace {self.name}: lower must be below upper on every axis")

    @property
    def center(self) -> np.ndarray:
        return (np.asarray(self.lower) + np.asarray(self.upper)) / 2

    @property
    def size(self) -> np.ndarray:
        return np.asarray(self.upper) - np.asarray(self.lower)


@dataclass(frozen=True)
class MotionConfig:
    """One object motion pattern (speeds m/s, angles deg, times s).

    ``planar`` = SE(2): translation in the table plane, rotation about z only.
    ``rotation_deg`` bounds the random rotation about each axis; ``rotation_period`` is
    how long one rotation segment lasts.  Disruptive motions add spikes of
    ``spike_speed`` lasting ``spike_duration`` every ``spike_interval`` seconds.
    """

    name: str
    description: str
    speed: tuple[float, float]
    rotation_deg: float
    planar: bool
    rotation_period: float = 2.0
    direction_change_period: float = 0.0
    spike_speed: tuple[float, float] = (0.0, 0.0)
    spike_duration: float = 0.0
    spike_interval: tuple[float, float] = (0.0, 0.0)
    #: ``bounce`` (the straight-line patterns above, reflected at the workspace walls) or one of
    #: the closed-form paths of :mod:`karl.sim.motion_families` (``arc``, ``sinusoid``,
    #: ``conveyor``, ``bspline``, ``spin``); ``trajectory`` is a file's (:attr:`trajectory_file`).
    family: str = "bounce"
    #: sinusoid: lateral amplitude (m) and frequency (Hz) ranges.
    amplitude: tuple[float, float] = (0.0, 0.0)
    frequency: tuple[float, float] = (0.0, 0.0)
    #: conveyor: speed swing as a fraction of the mean speed (in [0, 1]) and its period range (s).
    speed_variation: float = 0.0
    speed_period: tuple[float, float] = (0.0, 0.0)
    #: bspline: number of random waypoints of the closed path.
    waypoints: int = 0
    #: spin: rotation rate range (deg/s) in place.
    spin_rate_deg: tuple[float, float] = (0.0, 0.0)
    #: trajectory: the CSV file (:mod:`karl.sim.trajectory_file`).
    trajectory_file: str = ""

    def validate(self) -> None:
        if not 0 <= self.speed[0] <= self.speed[1]:
            raise ConfigError(f"motion {self.name}: need 0 ≤ speed[0] ≤ speed[1]")
        if self.rotation_deg < 0 or self.rotation_period <= 0:
            raise ConfigError(f"motion {self.name}: rotation_deg ≥ 0 and rotation_period > 0 required")
        if self.spike_duration > 0 and not 0 < self.spike_interval[0] <= self.spike_interval[1]:
            raise ConfigError(f"motion {self.name}: spike_interval must be positive and ordered")
        from karl.sim.motion_families import check_family

        check_family(self)

    @property
    def has_spikes(self) -> bool:
        return self.spike_duration > 0


def _named_tables(data: dict, key: str, cls: type, where: str) -> dict:
    tables = data.get(key)
    if not isinstance(tables, dict) or not tables:
        raise ConfigError(f"{where}: needs at least one [{key}.NAME] table")
    return {name: from_dict(cls, {"name": name, **t}, f"{where}:{key}.{name}") for name, t in tables.items()}


@lru_cache(maxsize=8)
def load_robot_config(path: Path | None = None) -> RobotConfig:
    path = path or builtin_path("robot")
    data = dict(read_toml(path))
    check_version(data, SUPPORTED_VERSION, str(path))
    if "profiles" in data:
        raise ConfigError(f"{path}: unknown top-level key 'profiles' (motion-limit profiles are [limits.NAME])")
    limits = data.pop("limits", None)
    if not isinstance(limits, dict) or not limits or not all(isinstance(t, dict) for t in limits.values()):
        raise ConfigError(f"{path}: needs at least one [limits.NAME] motion-limit profile table")
    # [limits.NAME] tables → RobotConfig.profiles[NAME], each profile carrying its name
    data["profiles"] = {name: {**t, "name": name} for name, t in limits.items()}
    return from_dict(RobotConfig, data, str(path))


@lru_cache(maxsize=8)
def load_camera_config(path: Path | None = None) -> CameraConfig:
    path = path or builtin_path("camera")
    data = read_toml(path)
    check_version(data, SUPPORTED_VERSION, str(path))
    return from_dict(CameraConfig, data, str(path))


@lru_cache(maxsize=8)
def load_workspaces(path: Path | None = None) -> dict[str, Workspace]:
    path = path or builtin_path("workspaces")
    data = read_toml(path)
    check_version(data, SUPPORTED_VERSION, str(path))
    if set(data) - {"version", "workspaces"}:
        raise ConfigError(f"{path}: unknown top-level keys {sorted(set(data) - {'version', 'workspaces'})}")
    return _named_tables(data, "workspaces", Workspace, str(path))


@lru_cache(maxsize=8)
def load_motions(path: Path | None = None) -> dict[str, MotionConfig]:
    path = path or builtin_path("motions")
    data = read_toml(path)
    check_version(data, SUPPORTED_VERSION, str(path))
    if set(data) - {"version", "motions", "trajectory"}:
        raise ConfigError(f"{path}: unknown top-level keys {sorted(set(data) - {'version', 'motions', 'trajectory'})}")
    return _named_tables(data, "motions", MotionConfig, str(path))


@lru_cache(maxsize=8)
def load_trajectory_limits(path: Path | None = None):
    """``motions.toml [trajectory]``: the checks of a trajectory file
    (:class:`karl.sim.trajectory_file.TrajectoryLimits`)."""
    from karl.sim.trajectory_file import TrajectoryLimits

    path = path or builtin_path("motions")
    data = read_toml(path)
    check_version(data, SUPPORTED_VERSION, str(path))
    if not isinstance(data.get("trajectory"), dict):
        raise ConfigError(f"{path}: needs a [trajectory] table (checks of trajectory files)")
    return from_dict(TrajectoryLimits, data["trajectory"], f"{path}:trajectory")


def get_limit_profile(name: str | None = None) -> LimitProfile:
    """Motion-limit profile by name from the built-in ``robot.toml`` (``arm.limit_profile``, i.e.
    ``cell_safe``, when None); unknown names list the allowed ones."""
    return load_robot_config().limits(name)


def get_workspace(name: str) -> Workspace:
    """Workspace by name (``W_EARL``, ``W_A``, ``W_B``, ``W_KARL``); unknown names list the allowed ones."""
    ws = load_workspaces()
    if name not in ws:
        raise UnknownNameError("workspace", name, ws)
    return ws[name]


def get_motion(name: str) -> MotionConfig:
    """Motion pattern by name; unknown names list the allowed ones."""
    ms = load_motions()
    if name not in ms:
        raise UnknownNameError("motion", name, ms)
    return ms[name]


SCENES = ("simple", "complex")


@dataclass(frozen=True)
class SceneConfig:
    """What one scene contains: the object (registry name or primitive) and obstacles.

    ``scene = "complex"`` adds a shelf and a wall beside the workspace (KARL §V-F).
    """

    object: str = "cylinder"
    scene: str = "simple"
    visual: bool = True
    table_size: tuple[float, float] = field(default=(1.6, 1.6))

    def validate(self) -> None:
        if self.scene not in SCENES:
            raise UnknownNameError("scene", self.scene, SCENES)
