"""The safety layer: :class:`SafeRobot` wraps every robot backend, and every command passes its rules.

:func:`karl.robot.backends.open_robot` returns only wrapped robots, and the control loop
(:mod:`karl.robot.session`) and the calibration refuse an unwrapped one.  Rules, in order, for each
joint-velocity command ``q̇_cmd`` (6,) rad/s issued at robot time ``t`` (config ``safety.toml``,
:class:`SafetyConfig`):

1. **watchdog**: the command comes more than ``deadline_periods`` control periods after the previous
   one → stop, fault latched.  A background thread (hardware and realtime simulation) applies the
   same deadline when no command comes at all.  The watchdog guards a moving arm: after a stop (any
   rule, or :meth:`SafeRobot.stop`) it rests until a command has set the arm moving again, so a slow
   step while the arm stands (e.g. the first cold registration) is no fault.
2. **invalid_command**: a non-finite value → stop, fault latched.  While a fault is latched every
   command is refused until :meth:`SafeRobot.reset_fault`.
3. **stale_pose**: no fresh object pose for longer than ``pose.max_age_s`` (the caller passes the pose
   age) → stop and hold, until a fresh pose comes.
4. **limits**: ``q̇ = JointLimiter(q, q̇_prev, q̇_cmd, Δt)`` with the profile ``limit_profile`` of
   ``robot.toml``: joint speed, TCP speed, joint acceleration (:mod:`karl.sim.limits`; scaled, not
   refused).
5. **joint_limit**: ``q + q̇ Δt`` within ``joints.margin`` rad of ``arm.lower``/``arm.upper`` and moving
   towards it → stop.
6. **workspace**: the TCP at the look-ahead configuration ``q_look = q + q̇ (Δt + T_brake)``
   (``T_brake = max_j |q̇_j| / a_j``, the time the profile's acceleration needs to stop) outside the
   box ``workspace.lower/upper`` (world frame) and not closer to it than the TCP is now → stop.
7. **collision**: ``q_look`` puts a robot geom within ``collision.margin`` of another robot link, the
   table or an obstacle of the cell's MuJoCo model (:class:`CollisionCheck`) → stop.

A stop commands zero speed through the backend's ``stop`` (hardware: ``speedStop`` at
``stop.joint_deceleration``); ``q̇_prev`` becomes 0, so the next command ramps up from rest within the
acceleration limit.  Each command returns a :class:`SafetyVerdict` (what was sent, which rule acted).
In a dry run (``dry_run=True``) the verdicts are the same but nothing reaches the arm or the gripper.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

import mujoco
import numpy as np

from karl.config import from_dict, load_file
from karl.errors import ConfigError, KarlError
from karl.robot.robot import JointState, Robot, check_joint_vector
from karl.sim.config import SCENES, load_robot_config
from karl.sim.limits import JointLimiter, tcp_position

log = logging.getLogger(__name__)

SUPPORTED_VERSION = 1

#: Rule names, in the order they are checked (``SafetyVerdict.rule``).
RULES = ("watchdog", "invalid_command", "fault", "stale_pose", "joint_limit", "workspace", "collision")
#: Rules whose stop latches a fault.
LATCHING = ("watchdog", "invalid_command")


# ----------------------------------------------------------------------------- config
@dataclass(frozen=True)
class WorkspaceBox:
    """``[workspace]``: box (world frame, m) the TCP may not leave."""

    lower: tuple[float, float, float]
    upper: tuple[float, float, float]

    def validate(self) -> None:
        if any(lo >= hi for lo, hi in zip(self.lower, self.upper)):
            raise ConfigError("workspace.lower must be below workspace.upper on every axis")


@dataclass(frozen=True)
class JointMargin:
    """``[joints]``: margin (rad) kept from the joint limits."""

    margin: float

    def validate(self) -> None:
        if not 0 <= self.margin < 0.5:
            raise ConfigError("joints.margin must be in [0, 0.5) rad")


@dataclass(frozen=True)
class CollisionRule:
    """``[collision]``: the model check of the next configuration."""

    enabled: bool
    #: m: robot geoms closer than this to another robot link or the static world count.
    margin: float
    #: static world of the model (``simple`` or ``complex``).
    scene: str

    def validate(self) -> None:
        if not 0 <= self.margin <= 0.1:
            raise ConfigError("collision.margin must be in [0, 0.1] m")
        if self.scene not in SCENES:
            raise ConfigError(f"collision.scene must be one of {list(SCENES)} (got {self.scene!r})")


@dataclass(frozen=True)
class PoseRule:
    """``[pose]``: stale-pose stop."""

    #: s without a fresh object pose before the arm is stopped.
    max_age_s: float

    def validate(self) -> None:
        if not 0 < self.max_age_s <= 10:
            raise ConfigError("pose.max_age_s must be in (0, 10] s")


@dataclass(frozen=True)
class WatchdogRule:
    """``[watchdog]``: the loop deadline."""

    #: control periods a step may take before the watchdog stops the arm.
    deadline_periods: float

    def validate(self) -> None:
        if not 1 <= self.deadline_periods <= 20:
            raise ConfigError("watchdog.deadline_periods must be in [1, 20]")


@dataclass(frozen=True)
class StopRule:
    """``[stop]``: how a stop decelerates on hardware."""

    #: rad/s² of ``speedStop``.
    joint_deceleration: float

    def validate(self) -> None:
        if not 0.5 <= self.joint_deceleration <= 40:
            raise ConfigError("stop.joint_deceleration must be in [0.5, 40] rad/s^2")


@dataclass(frozen=True)
class SafetyConfig:
    """``safety.toml`` (see the file for the meaning of every key)."""

    version: int
    limit_profile: str
    workspace: WorkspaceBox
    joints: JointMargin
    collision: CollisionRule
    pose: PoseRule
    watchdog: WatchdogRule
    stop: StopRule

    def validate(self) -> None:
        from karl.errors import UnknownNameError

        try:
            load_robot_config().limits(self.limit_profile)
        except UnknownNameError as e:
            raise ConfigError(f"limit_profile: {e}") from None

    def replace(self, **overrides) -> SafetyConfig:
        """A validated copy with top-level keys (or whole tables as dicts) changed."""
        data = {**asdict(self), **overrides}
        return from_dict(SafetyConfig, data, "safety overrides")

    def as_dict(self) -> dict:
        return asdict(self)


@lru_cache(maxsize=8)
def load_safety_config(path: Path | None = None) -> SafetyConfig:
    """Read and validate ``safety.toml`` (the built-in one when ``path`` is None)."""
    return load_file(SafetyConfig, path, "safety", SUPPORTED_VERSION)


# ----------------------------------------------------------------------------- collision model
class CollisionCheck:
    """Self- and static-world collision test of arm configurations on the cell's MuJoCo model.

    The model is :func:`karl.sim.scene.build_scene` of ``scene`` (visuals off) with the target object
    parked out of reach and ignored: touching the target is the task.  Every robot collision geom gets
    ``margin`` (m), so MuJoCo reports pairs closer than it; any reported pair counts, except the geom
    pairs already that close at the home configuration (``robot.toml arm.home``): those are parts of one
    joint (the base housing around the shoulder), which the margin would otherwise always flag.
    """

    def __init__(self, scene: str = "simple", margin: float = 0.01) -> None:
        from karl.objects.spec import primitive_object
        from karl.sim.config import SceneConfig
        from karl.sim.scene import build_scene

        obj = primitive_object("box")
        self.model, self.info = build_scene(
            obj, SceneConfig(object=obj.name, scene=scene, visual=False), mode="kinematic"
        )
        self.model.geom_margin[self.info.robot_geoms] = margin
        self.margin = margin
        self.data = mujoco.MjData(self.model)
        self._is_obj = self.info.geom_is_object
        self._qpos = self.info.home_qpos.copy()
        oa = self.info.object_qpos_adr
        self._qpos[oa : oa + 3] = (-5.0, 0.0, -5.0)
        self._structural: set[tuple[int, int]] = set()
        self._structural = {
            self._key(g1, g2) for g1, g2 in self._contacts(self._qpos[self.info.arm_qpos_adr])
        }

    @staticmethod
    def _key(g1: int, g2: int) -> tuple[int, int]:
        return (g1, g2) if g1 < g2 else (g2, g1)

    def _contacts(self, q: np.ndarray) -> list[tuple[int, int]]:
        d, m = self.data, self.model
        d.qpos[:] = self._qpos
        d.qpos[self.info.arm_qpos_adr] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        out = []
        for c in d.contact[: d.ncon]:
            g1, g2 = int(c.geom1), int(c.geom2)
            if self._is_obj[g1] or self._is_obj[g2] or self._key(g1, g2) in self._structural:
                continue
            out.append((g1, g2))
        return out

    def pairs(self, q: np.ndarray) -> list[tuple[str, str]]:
        """Geom name pairs closer than the margin at joint angles ``q`` (6,) rad (fingers open)."""
        m = self.model
        return sorted({(m.geom(g1).name, m.geom(g2).name) for g1, g2 in self._contacts(np.asarray(q, float))})

    def __call__(self, q: np.ndarray) -> bool:
        """True when ``q`` (6,) rad is in collision (see :meth:`pairs`)."""
        return bool(self.pairs(q))


# ----------------------------------------------------------------------------- the layer
@dataclass(frozen=True)
class SafetyVerdict:
    """What the safety layer did with one command.

    Attributes:
        qd: (6,) rad/s joint speeds sent to the arm (zeros after a stop).
        rule: None when the (possibly limited) command passed, else the :data:`RULES` name that stopped
            the arm.
        scaled: the motion limits changed the command.
        sent: the command reached the arm (False in a dry run).
        t: robot time of the decision, s.
        q: (6,) joint angles (rad) the position rules were checked at (NaN when no rule needed them).
    """

    qd: np.ndarray
    rule: str | None
    scaled: bool
    sent: bool
    t: float = float("nan")
    q: np.ndarray = dataclasses.field(default_factory=lambda: np.full(6, np.nan))

    @property
    def stopped(self) -> bool:
        return self.rule is not None


class SafetyFault(KarlError):
    """The safety layer latched a fault (watchdog, invalid command); the arm stays stopped."""


class SafeRobot:
    """A :class:`~karl.robot.robot.Robot` behind the rules of the module docstring.

    Args:
        robot: the backend.
        cfg: safety config (``safety.toml`` when None).
        period_s: the control loop's period Δt, s (the deadline is ``deadline_periods · Δt``).
        require_pose: apply the stale-pose rule (off only for moves without an object, e.g. calibration).
        dry_run: decide every command but never send one (nor a gripper or stop command).
        watchdog_thread: run the background watchdog; None: when the backend's clock runs on its own
            (``robot.realtime``, True for hardware).
        collision: a prebuilt :class:`CollisionCheck` to share (built from ``cfg.collision`` when None).
    """

    def __init__(
        self,
        robot: Robot,
        cfg: SafetyConfig | None = None,
        *,
        period_s: float,
        require_pose: bool = True,
        dry_run: bool = False,
        watchdog_thread: bool | None = None,
        collision: CollisionCheck | None = None,
    ) -> None:
        if isinstance(robot, SafeRobot):
            raise KarlError("this robot is already behind the safety layer")
        if not period_s > 0:
            raise KarlError(f"the control period must be positive (got {period_s} s)")
        self._robot = robot
        self.cfg = cfg or load_safety_config()
        self.period_s = float(period_s)
        self.require_pose = require_pose
        self.dry_run = dry_run
        rc = load_robot_config()
        self.profile = rc.limits(self.cfg.limit_profile)
        from karl.sim.robot import gripper_geometry

        self.p_tool0_tcp = gripper_geometry().tcp  # the gripper base frame is the flange frame
        self._limiter = JointLimiter(self.profile, self.p_tool0_tcp)
        self.base_pos = np.asarray(rc.arm.base_pos, float)
        self.q_lower = np.asarray(rc.arm.lower) + self.cfg.joints.margin
        self.q_upper = np.asarray(rc.arm.upper) - self.cfg.joints.margin
        self._box_lo = np.asarray(self.cfg.workspace.lower)
        self._box_hi = np.asarray(self.cfg.workspace.upper)
        self._accel = np.asarray(self.profile.joint_acceleration, float)
        c = self.cfg.collision
        self.collision = None
        if c.enabled:
            self.collision = collision if collision is not None else CollisionCheck(c.scene, c.margin)
        self.deadline_s = self.cfg.watchdog.deadline_periods * self.period_s
        self.qd_prev = np.zeros(6)
        self.fault: str | None = None
        self.stops: dict[str, int] = {r: 0 for r in RULES}
        self._last_cmd_t: float | None = None
        self._lock = threading.Lock()
        self._stop_evt = threading.Event()
        self._thread: threading.Thread | None = None
        if watchdog_thread is None:
            watchdog_thread = bool(getattr(robot, "realtime", True))
        if watchdog_thread:
            self._thread = threading.Thread(target=self._watch, name="karl-watchdog", daemon=True)
            self._thread.start()

    # -------------------------------------------------------------- reads (delegated)
    @property
    def backend(self) -> str:
        """Name of the wrapped backend (``sim``, ``rtde``)."""
        return str(getattr(self._robot, "name", type(self._robot).__name__))

    @property
    def realtime(self) -> bool:
        return bool(getattr(self._robot, "realtime", True))

    def time(self) -> float:
        return self._robot.time()

    def sleep_until(self, t: float) -> None:
        self._robot.sleep_until(t)

    def joint_state(self) -> JointState:
        return self._robot.joint_state()

    def T_base_flange(self) -> np.ndarray:
        return self._robot.T_base_flange()

    def gripper_width(self) -> float:
        return self._robot.gripper_width()

    def tcp_world(self, q: np.ndarray) -> np.ndarray:
        """TCP position (3,) m, world frame, at joint angles ``q`` (6,) rad."""
        return tcp_position(np.asarray(q, float)[None], self.p_tool0_tcp)[0] + self.base_pos

    # -------------------------------------------------------------- commands
    def command_joint_velocity(self, qd: np.ndarray, *, pose_age_s: float | None = None) -> SafetyVerdict:
        """Pass ``qd`` (6,) rad/s through the rules; ``pose_age_s`` = s since the last fresh object pose."""
        with self._lock:
            now = self._robot.time()
            late = self._last_cmd_t is not None and now - self._last_cmd_t > self.deadline_s
            if late and self.fault is None:
                log.warning(
                    "watchdog: %.3f s between commands (deadline %.3f s)",
                    now - self._last_cmd_t,
                    self.deadline_s,
                )
                self._latch("watchdog")
            self._last_cmd_t = now
            if self.fault is not None:
                return self._halt("fault" if not late else "watchdog", now)
            qd_cmd = np.asarray(qd, float).reshape(-1)
            if qd_cmd.shape != (6,) or not np.all(np.isfinite(qd_cmd)):
                self._latch("invalid_command")
                return self._halt("invalid_command", now)
            if self.require_pose and (pose_age_s is None or not pose_age_s <= self.cfg.pose.max_age_s):
                return self._halt("stale_pose", now)
            q = np.asarray(self._robot.joint_state().q, float)
            qd_lim = self._limiter(q[None], self.qd_prev[None], qd_cmd[None], self.period_s)[0]
            rule = self._check_motion(q, qd_lim)
            if rule is not None:
                return self._halt(rule, now, q)
            if not self.dry_run:
                self._robot.command_joint_velocity(qd_lim)
            self.qd_prev = qd_lim
            return SafetyVerdict(
                qd_lim.copy(),
                None,
                not np.allclose(qd_lim, qd_cmd, rtol=0, atol=1e-12),
                not self.dry_run,
                now,
                q.copy(),
            )

    def _check_motion(self, q: np.ndarray, qd: np.ndarray) -> str | None:
        """The position rules 5–7 for the limited command ``qd`` at joint angles ``q``."""
        dt = self.period_s
        q_next = q + qd * dt
        if np.any((q_next < self.q_lower) & (qd < 0)) or np.any((q_next > self.q_upper) & (qd > 0)):
            return "joint_limit"
        t_brake = float(np.max(np.abs(qd) / self._accel))
        q_look = q + qd * (dt + t_brake)
        out_now = self._outside(self.tcp_world(q))
        out_look = self._outside(self.tcp_world(q_look))
        if out_look > 0 and out_look >= out_now - 1e-9:
            return "workspace"
        if self.collision is not None and self.collision(q_look):
            return "collision"
        return None

    def _outside(self, p: np.ndarray) -> float:
        """Distance (m) from ``p`` (3,) to the workspace box, 0 inside."""
        return float(np.linalg.norm(np.maximum(self._box_lo - p, 0.0) + np.maximum(p - self._box_hi, 0.0)))

    def _halt(self, rule: str, t: float, q: np.ndarray | None = None) -> SafetyVerdict:
        self.stops[rule] += 1
        if not self.dry_run:
            self._robot.stop()
        self.qd_prev = np.zeros(6)
        self._last_cmd_t = None  # a stopped arm needs no watchdog until it moves again
        return SafetyVerdict(
            np.zeros(6), rule, False, False, t, np.full(6, np.nan) if q is None else q.copy()
        )

    def _latch(self, rule: str) -> None:
        if self.fault is None:
            self.fault = rule
            log.error("safety fault latched: %s", rule)

    def reset_fault(self) -> None:
        """Clear a latched fault (an operator's decision) and restart the watchdog's clock."""
        with self._lock:
            self.fault = None
            self._last_cmd_t = None

    def stop(self) -> None:
        """Stop the arm now (always allowed).  The watchdog rests until the next command: it guards an arm
        that follows a command, not one told to stand still."""
        with self._lock:
            self.qd_prev = np.zeros(6)
            self._last_cmd_t = None
            if not self.dry_run:
                self._robot.stop()

    def gripper_open(self) -> None:
        if not self.dry_run:
            self._robot.gripper_open()

    def gripper_close(self) -> None:
        if self.fault is None and not self.dry_run:
            self._robot.gripper_close()

    def _watch(self) -> None:
        """Background watchdog: stop the arm when no command came within the deadline."""
        poll = self.period_s / 4
        while not self._stop_evt.wait(poll):
            with self._lock:
                t = self._last_cmd_t
                if t is None or self.fault is not None:
                    continue
                if self._robot.time() - t > self.deadline_s:
                    log.warning("watchdog: no command for %.3f s", self._robot.time() - t)
                    self._latch("watchdog")
                    self.stops["watchdog"] += 1
                    if not self.dry_run:
                        self._robot.stop()
                    self.qd_prev = np.zeros(6)

    def close(self) -> None:
        """Stop the watchdog thread, stop the arm and close the backend."""
        self._stop_evt.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
        try:
            self.stop()
        finally:
            self._robot.close()

    def __enter__(self) -> SafeRobot:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def require_safe(robot: object) -> SafeRobot:
    """``robot`` if it is behind the safety layer, else a :class:`KarlError` (nothing bypasses it)."""
    if not isinstance(robot, SafeRobot):
        raise KarlError("a robot must be driven through the safety layer (karl.robot.backends.open_robot)")
    return robot


__all__ = [
    "RULES",
    "CollisionCheck",
    "SafeRobot",
    "SafetyConfig",
    "SafetyFault",
    "SafetyVerdict",
    "check_joint_vector",
    "load_safety_config",
    "require_safe",
]
