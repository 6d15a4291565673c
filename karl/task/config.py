"""Configuration of the batched eye-on-hand environment (``karl/config/env.toml``)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

from karl.config import builtin_path, check_version, from_dict, read_toml
from karl.errors import ConfigError, KarlError, UnknownNameError
from karl.sim.config import SCENES, load_motions, load_workspaces

START_MODES = ("home", "center", "random")
OBJECT_STARTS = ("boundary", "near")
LOST_SOURCES = ("ekf", "last")
JUDGES = ("kinematic", "physics")
#: Physics worlds of the physics judge (:data:`karl.sim.grasp_physics.WORLDS`).
JUDGE_WORLDS = ("arm", "hand")
#: Rules of the kinematic judge (:data:`karl.task.grasp_event.CLOSE_RULES`).
CLOSE_RULES = ("contact", "keypoints")
REACQUIRE = ("reregister", "none")
LOST_TARGETS = ("grasp", "view")
#: Who moves the arm while the pose is lost beyond the tracker's bridge (``EnvConfig.lost_control``).
LOST_CONTROLS = ("policy", "look_at")
BLACKOUT_TRIGGERS = ("time", "approach")
OBS_LAYOUTS = (1, 2)


@dataclass(frozen=True)
class EnvConfig:
    """Settings of :class:`~karl.sim.batched_env.KarlVecEnv` (units: m, s, Hz, rad unless ``_deg``).

    See ``karl/config/env.toml`` for the meaning of each key.
    """

    version: int = 2
    object: str = "cylinder"
    scene: str = "simple"
    workspace: str = "W_EARL"
    motions: dict[str, float] = field(default_factory=lambda: {"linear": 0.7, "random": 0.3})
    control_hz: float = 10.0
    episode_time: float = 35.0
    limit_profile: str = "cell_safe"
    start: str = "center"
    start_noise: float = 0.15
    object_start: str = "boundary"
    near_radius: float = 0.12
    tracking_failure_after: float = -1.0
    terminate_on_collision: bool = True
    close_threshold: float = 0.5
    close_distance: float = 0.025
    close_max_rel_speed: float = 0.08
    close_rule: str = "contact"
    close_max_penetration: float = 0.006
    close_min_alignment: float = 0.3
    close_min_patch: float = 0.003
    close_contact_slack: float = 0.003
    judge: str = "kinematic"
    #: The physics judge's world: "arm" (full UR5e on its servos) or "hand" (the gripper alone on the
    #: commanded flange pose), :class:`~karl.sim.grasp_physics.GraspPhysics`.
    judge_world: str = "arm"
    settle_time: float = 0.2
    lift_height: float = 0.10
    hold_time: float = 1.0
    max_grasp_attempts: int = 0
    grasp_guard: bool = True
    blackout_prob: float = 0.0
    blackout_time: tuple[float, float] = (1.0, 3.0)
    blackout_start: tuple[float, float] = (1.0, 4.0)
    #: When a forced blackout begins: ``"time"``, at a time drawn from ``blackout_start``; ``"approach"``,
    #: at the first step inside ``blackout_start`` at which the gripper is open and its keypoints are within
    #: ``d`` m of the selected grasp's (``d`` drawn per episode from ``blackout_approach``), and at
    #: ``blackout_start[1]`` at the latest, so the loss falls in the approach whatever the method's speed.
    blackout_trigger: str = "time"
    blackout_approach: tuple[float, float] = (0.10, 0.25)
    oracle_noise: bool = True
    lost_pose_source: str = "ekf"
    lost_target: str = "grasp"
    #: ``lost_target = "view"``: the view pose backs off from the selected grasp along its approach axis by
    #: ``view_backoff[0] + view_backoff[1] · 3σ`` m (3σ: the EKF's position radius), at most ``view_backoff[2]``.
    view_backoff: tuple[float, float, float] = (0.08, 2.0, 0.25)
    #: Who moves the arm while the pose is lost beyond ``tracker_bridge_s`` and the gripper is open:
    #: ``"policy"`` (the controller's action), or ``"look_at"``, a scripted servo that turns the wrist camera
    #: onto the EKF mean and holds it at a standoff (:func:`karl.estimation.recovery.look_at_twist`), the
    #: gripper kept open, until the pose is back (``docs/task.md``, "Looking for a lost object").
    lost_control: str = "policy"
    #: ``lost_control = "look_at"``: standoff ``[min m, max m, gain on 3σ]`` (``LookAtGains``).
    look_at: tuple[float, float, float] = (0.30, 0.50, 1.0)
    reacquire: str = "reregister"
    tracker_bridge_s: float = 0.3
    max_seeded_attempts: int = 3
    obs_layout: int = 2
    collision_worker: bool = False
    #: A trajectory file (CSV, :mod:`karl.sim.trajectory_file`) every episode's object follows
    #: instead of ``motions``; "" = none.
    trajectory: str = ""

    def look_at_gains(self):
        """The look-at servo's :class:`~karl.estimation.recovery.LookAtGains` (``look_at``'s standoff)."""
        from karl.estimation.recovery import LookAtGains

        if len(self.look_at) != 3:
            raise ConfigError(f"look_at must be [standoff min m, max m, gain on 3σ] (got {list(self.look_at)})")
        lo, hi, gain = (float(x) for x in self.look_at)
        return LookAtGains(standoff_min=lo, standoff_max=hi, standoff_gain=gain)

    def validate(self) -> None:
        if self.scene not in SCENES:
            raise UnknownNameError("scene", self.scene, SCENES)
        ws = load_workspaces()
        if self.workspace not in ws:
            raise UnknownNameError("workspace", self.workspace, ws)
        ms = load_motions()
        for m, p in self.motions.items():
            if m not in ms:
                raise UnknownNameError("motion", m, ms)
            if p < 0:
                raise ConfigError(f"motion probability for {m!r} must be ≥ 0 (got {p})")
        if not self.motions or sum(self.motions.values()) <= 0:
            raise ConfigError("motions needs at least one pattern with positive probability")
        if self.start not in START_MODES:
            raise UnknownNameError("start mode", self.start, START_MODES)
        if self.object_start not in OBJECT_STARTS:
            raise UnknownNameError("object start", self.object_start, OBJECT_STARTS)
        if self.lost_pose_source not in LOST_SOURCES:
            raise UnknownNameError("lost pose source", self.lost_pose_source, LOST_SOURCES)
        if self.control_hz <= 0 or self.episode_time <= 0:
            raise ConfigError("control_hz and episode_time must be positive")
        if not 0 <= self.blackout_prob <= 1:
            raise ConfigError("blackout_prob must be in [0, 1]")
        if self.max_grasp_attempts < 0:
            raise ConfigError("max_grasp_attempts must be ≥ 0 (0: unlimited inside the time limit)")
        if self.judge not in JUDGES:
            raise UnknownNameError("grasp judge", self.judge, JUDGES)
        if self.judge_world not in JUDGE_WORLDS:
            raise UnknownNameError("physics judge world", self.judge_world, JUDGE_WORLDS)
        if self.close_rule not in CLOSE_RULES:
            raise UnknownNameError("kinematic judge rule", self.close_rule, CLOSE_RULES)
        for name in ("close_max_penetration", "close_min_patch", "close_contact_slack"):
            if not 0 <= getattr(self, name) < 0.05:
                raise ConfigError(f"{name} must be in [0, 0.05) m (got {getattr(self, name)})")
        if not -1.0 <= self.close_min_alignment <= 1.0:
            raise ConfigError(
                f"close_min_alignment is a cosine: it must be in [-1, 1] (got {self.close_min_alignment})")
        if self.lost_target not in LOST_TARGETS:
            raise UnknownNameError("lost target", self.lost_target, LOST_TARGETS)
        if self.lost_control not in LOST_CONTROLS:
            raise UnknownNameError("lost control", self.lost_control, LOST_CONTROLS)
        try:
            self.look_at_gains().validate()
        except KarlError as e:
            raise ConfigError(str(e)) from None
        b0, gain, bmax = self.view_backoff
        if not (0 <= b0 <= bmax <= 1.0 and gain >= 0):
            raise ConfigError("view_backoff must be [base m, gain on 3σ, max m] with 0 ≤ base ≤ max ≤ 1 and "
                              f"gain ≥ 0 (got {list(self.view_backoff)})")
        if self.reacquire not in REACQUIRE:
            raise UnknownNameError("re-acquisition mode", self.reacquire, REACQUIRE)
        if self.obs_layout not in OBS_LAYOUTS:
            raise UnknownNameError("observation layout", str(self.obs_layout), [str(x) for x in OBS_LAYOUTS])
        for name in ("close_distance", "close_max_rel_speed", "lift_height"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be positive (got {getattr(self, name)})")
        for name in ("settle_time", "hold_time", "tracker_bridge_s"):
            if not getattr(self, name) >= 0:
                raise ConfigError(f"{name} must be ≥ 0 s (got {getattr(self, name)})")
        if self.blackout_trigger not in BLACKOUT_TRIGGERS:
            raise UnknownNameError("blackout trigger", self.blackout_trigger, BLACKOUT_TRIGGERS)
        for name in ("blackout_time", "blackout_start", "blackout_approach"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                what = "distances ≥ 0 m" if name == "blackout_approach" else "times ≥ 0 s"
                raise ConfigError(f"{name} must be an increasing pair of {what} (got {[lo, hi]})")
        from karl.sim.config import load_robot_config

        load_robot_config().limits(self.limit_profile)  # unknown profile: one-line error
        if self.trajectory:
            from karl.sim.trajectory_file import load_trajectory

            load_trajectory(self.trajectory)  # a bad file: one-line error now, not at the first reset

    @property
    def dt(self) -> float:
        """Control period (s)."""
        return 1.0 / self.control_hz

    @property
    def max_steps(self) -> int:
        return int(round(self.episode_time * self.control_hz))

    def replace(self, **overrides: Any) -> "EnvConfig":
        """A validated copy with some keys changed (unknown keys are a ConfigError)."""
        data = {**dataclasses.asdict(self), **overrides}
        return from_dict(EnvConfig, data, "env overrides")


@lru_cache(maxsize=4)
def load_env_config(path: Path | None = None) -> EnvConfig:
    path = path or builtin_path("env")
    data = read_toml(path)
    check_version(data, 2, str(path))
    return from_dict(EnvConfig, data, str(path))
