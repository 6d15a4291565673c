"""The ``sim`` backend: a MuJoCo cell behind the :class:`~karl.robot.robot.Robot` and
:class:`~karl.robot.camera.Camera` protocols (the default backend; every test uses it).

:class:`SimWorld` is the cell: the scene of :func:`karl.sim.scene.build_scene` (UR5e, 2F-85, wrist
camera, table, optional shelf and wall, one object), the arm's joint state, the gripper's opening,
the object's scripted motion (:class:`karl.sim.motion.ObjectMotion`) and the clock.  The arm follows
the last joint-velocity command exactly (the kinematic world of training: ``q ← q + q̇ Δt``, clipped
at the joint limits).  The gripper's opening moves towards open (the stroke) or closed (0) at the
2F-85's speed; closing, it stops where both pads meet the object inside their sweep (the object's
extent between them, :func:`karl.task.grasp_event.pad_contacts`), and from then on the object rides
with the TCP (its scripted motion paused) until the gripper opens again.  No forces, no slip: a
stand-in that lets a simulated session end in a held object, not a grasp judge.

Clock: by default the world's time is simulated and advances only in :meth:`SimWorld.advance_to`
(``SimRobot.sleep_until``), in sub-steps of at most ``substep_s``, so a slow perception step costs no
simulated time.  ``realtime=True`` ties it to the wall clock instead (time runs on while the loop
works), which is what the loop watchdog is tested with.

:class:`SimRobot` and :class:`SimCamera` are two views on one world; open them with
:func:`karl.robot.backends.open_robot` / :func:`~karl.robot.backends.open_camera`, which put the
robot behind the safety layer.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import mujoco
import numpy as np

from karl.geometry import invert, make_T, mat_to_quat
from karl.objects.spec import ObjectSpec, primitive_object
from karl.perception.camera import RgbdFrame, WristCamera, camera_pose_cv, object_geom_ids
from karl.robot.camera import CameraIntrinsics
from karl.robot.robot import JointState, check_joint_vector
from karl.sim import keyed_random as kr
from karl.sim.config import (
    CameraConfig,
    SceneConfig,
    get_motion,
    get_workspace,
    load_camera_config,
    load_robot_config,
)
from karl.sim.kinematics import dh_fk
from karl.sim.motion import ObjectMotion
from karl.sim.scene import build_scene

#: Longest integration sub-step of the simulated world, s.
SUBSTEP_S = 0.01


class SimWorld:
    """A simulated cell (module docstring).

    Args:
        obj: the object on the table (a 6 cm box primitive when None).
        scene: ``"simple"`` (table) or ``"complex"`` (shelf and wall too).
        motion: the object's motion pattern (``motions.toml``); ``None`` keeps it still.
        workspace: the box the object moves in (``workspaces.toml``).
        seed: keys the object's start and motion (:mod:`karl.sim.keyed_random`, row 0, episode 0) and
            the depth noise.
        q0: (6,) start joint angles, rad (``robot.toml arm.home`` when None).
        object_start: ``"near"`` (within ``near_radius`` m of the point below the TCP, so the camera sees
            it at the start), ``"boundary"`` (the motion's own start on a workspace face) or ``"away"``
            (parked off the table, out of view: calibration).
        camera_cfg: wrist camera (``camera.toml`` when None).
        realtime: the world's clock is the wall clock (see the module docstring).
        decorate: passed to :func:`~karl.sim.scene.build_scene` (adds e.g. a calibration board).
        visual: build the visual geoms (a camera needs them; a robot alone does not).
    """

    def __init__(
        self,
        obj: ObjectSpec | None = None,
        *,
        scene: str = "simple",
        motion: str | None = "linear",
        workspace: str = "W_EARL",
        seed: int = 0,
        q0: np.ndarray | None = None,
        object_start: str = "near",
        near_radius: float = 0.05,
        camera_cfg: CameraConfig | None = None,
        realtime: bool = False,
        decorate: Callable[[mujoco.MjSpec], None] | None = None,
        visual: bool = True,
    ) -> None:
        self.obj = obj or primitive_object("box")
        self.camera_cfg = camera_cfg or load_camera_config()
        self.robot_cfg = load_robot_config()
        self.scene = scene
        self.model, self.info = build_scene(
            self.obj,
            SceneConfig(object=self.obj.name, scene=scene, visual=visual),
            mode="kinematic",
            camera_cfg=self.camera_cfg,
            decorate=decorate,
        )
        self.data = mujoco.MjData(self.model)
        arm = self.robot_cfg.arm
        self.q_lower, self.q_upper = np.asarray(arm.lower), np.asarray(arm.upper)
        self.base_pos = np.asarray(arm.base_pos, float)
        self.q = check_joint_vector(arm.home if q0 is None else q0, "q0").copy()
        self.qd = np.zeros(6)
        self.qd_cmd = np.zeros(6)
        g = self.robot_cfg.gripper
        self.stroke, self.gripper_speed = g.stroke, g.speed
        self.width = g.stroke
        self.width_goal = g.stroke
        from karl.sim.robot import gripper_geometry

        self._geo = gripper_geometry()
        self.T_tool0_tcp = make_T(self._geo.tcp, np.eye(3))
        #: ``T_tcp_obj`` (4, 4) while the gripper holds the object, else None.
        self.held: np.ndarray | None = None
        self._contact = None
        self.realtime = realtime
        self._t0 = time.monotonic()
        self.t = 0.0
        self.rng = np.random.default_rng(seed)
        self.moving = motion is not None
        ws = get_workspace(workspace)
        self.motion = ObjectMotion(1, ws, self.obj.rest_height)
        if motion is not None:
            keys = kr.episode_keys(seed, 0, np.zeros(1, np.int64))
            self.motion.reset_keyed(np.zeros(1, int), [get_motion(motion)], np.zeros(1, int), keys)
        else:
            self.motion.p_world_obj[0] = self.motion.lower
        self._place_object(object_start, near_radius)
        self._write_qpos()

    # ------------------------------------------------------------------ state
    def _place_object(self, how: str, radius: float) -> None:
        m = self.motion
        if how == "near":
            p = self.T_world_flange(self.q)[:3, 3] + self.rng.uniform(-radius, radius, 3) * (1.0, 1.0, 0.0)
            p[2] = m.lower[2]
            m.p_world_obj[0] = np.clip(p, m.lower, m.upper)
        elif how == "away":
            m.p_world_obj[0] = (-1.5, 0.0, 1.0)
            m.v_world[:] = m.v_base[:] = m.w_world[:] = 0.0
            self.moving = False
        elif how != "boundary":
            from karl.errors import UnknownNameError

            raise UnknownNameError("object start", how, ("near", "boundary", "away"))

    def _write_qpos(self) -> None:
        d, info = self.data, self.info
        d.qpos[:] = info.home_qpos
        d.qpos[info.arm_qpos_adr] = self.q
        d.qpos[info.finger_qpos_adr] = self._geo.slide(self.width)  # the camera sees the fingers where they are
        oa = info.object_qpos_adr
        d.qpos[oa : oa + 3] = self.motion.p_world_obj[0]
        d.qpos[oa + 3 : oa + 7] = self.motion.q_world_obj[0]
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_camlight(self.model, d)

    def now(self) -> float:
        """The world's time, s (wall-clock seconds since start when ``realtime``)."""
        return time.monotonic() - self._t0 if self.realtime else self.t

    def sync(self) -> None:
        """Bring the state up to :meth:`now` (only a realtime world runs on by itself)."""
        if self.realtime:
            self.advance_to(self.now())

    def advance_to(self, t: float) -> None:
        """Integrate arm, gripper and object to time ``t`` (s) under the current commands."""
        while self.t < t - 1e-12:
            h = min(SUBSTEP_S, t - self.t)
            q = self.q + self.qd_cmd * h
            at_lim = (q <= self.q_lower) | (q >= self.q_upper)
            self.q = np.clip(q, self.q_lower, self.q_upper)
            self.qd = np.where(at_lim, 0.0, self.qd_cmd)
            self._gripper_step(h)
            if self.held is not None:
                self._set_object(self.T_world_tcp() @ self.held)
            elif self.moving:
                self.motion.step(h)
            self.t += h
        self._write_qpos()

    def T_world_tcp(self) -> np.ndarray:
        """(4, 4) TCP pose in the world (UR5e DH chain)."""
        T = dh_fk(self.q[None])[0]
        T[:3, 3] += self.base_pos
        return T @ self.T_tool0_tcp

    def _set_object(self, T_world_obj: np.ndarray) -> None:
        self.motion.p_world_obj[0] = T_world_obj[:3, 3]
        self.motion.q_world_obj[0] = mat_to_quat(T_world_obj[:3, :3])

    def _gripper_step(self, h: float) -> None:
        """Move the opening by at most ``speed · h`` towards its goal; closing stops on the object."""
        if self.width_goal >= self.width:
            self.held = None  # opening (or open) lets go
            self.width = min(self.width_goal, self.width + self.gripper_speed * h)
            return
        if self.held is not None:
            return  # the pads rest on the object
        new = max(self.width_goal, self.width - self.gripper_speed * h)
        from karl.task.grasp_event import contact_model, pad_contacts

        if self._contact is None:
            self._contact = contact_model(self.obj)
        T_world_tcp = self.T_world_tcp()
        T_obj_tcp = invert(self.T_world_obj) @ T_world_tcp
        reach = pad_contacts(self._contact, T_obj_tcp[None], np.array([new]))[0][0]  # (2,) m, −1 = nothing
        if np.all(reach >= 0) and new <= reach.sum():
            new = float(reach.sum())
            self.held = invert(T_world_tcp) @ self.T_world_obj
        self.width = new

    def T_world_flange(self, q: np.ndarray) -> np.ndarray:
        """(4, 4) flange (``tool0``) pose in the world at joint angles ``q`` (6,) rad (MuJoCo model)."""
        d = mujoco.MjData(self.model)
        d.qpos[:] = self.info.home_qpos
        d.qpos[self.info.arm_qpos_adr] = q
        mujoco.mj_kinematics(self.model, d)
        return _site_pose(self.model, d, "tool0")

    @property
    def T_world_obj(self) -> np.ndarray:
        """(4, 4) true object pose (simulation only: for scoring, never for control)."""
        return make_T(self.motion.p_world_obj[0], self.motion.q_world_obj[0])


def model_T_flange_cam(model: mujoco.MjModel, info) -> np.ndarray:
    """(4, 4) ``T_flange_cam`` of the model's wrist camera (OpenCV axes), read off the compiled model."""
    d = mujoco.MjData(model)
    d.qpos[:] = info.home_qpos
    mujoco.mj_forward(model, d)  # (mj_kinematics alone does not place cameras)
    return invert(_site_pose(model, d, "tool0")) @ camera_pose_cv(d, info.camera)


def _site_pose(model: mujoco.MjModel, data: mujoco.MjData, name: str) -> np.ndarray:
    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name)
    return make_T(data.site_xpos[sid], data.site_xmat[sid].reshape(3, 3))


class SimRobot:
    """The arm and gripper of a :class:`SimWorld` (the :class:`~karl.robot.robot.Robot` protocol)."""

    name = "sim"

    def __init__(self, world: SimWorld) -> None:
        self.world = world
        self.realtime = world.realtime

    def time(self) -> float:
        return self.world.now()

    def sleep_until(self, t: float) -> None:
        w = self.world
        if w.realtime:
            delay = t - w.now()
            if delay > 0:
                time.sleep(delay)
            w.sync()
        else:
            w.advance_to(t)

    def joint_state(self) -> JointState:
        w = self.world
        w.sync()
        return JointState(w.t, w.q.copy(), w.qd.copy())

    def T_base_flange(self) -> np.ndarray:
        w = self.world
        w.sync()
        T_world_base = make_T(w.base_pos, np.eye(3))
        return invert(T_world_base) @ _site_pose(w.model, w.data, "tool0")

    def command_joint_velocity(self, qd: np.ndarray) -> None:
        w = self.world
        w.sync()
        w.qd_cmd = check_joint_vector(qd, "qd").copy()

    def gripper_open(self) -> None:
        self.world.sync()
        self.world.width_goal = self.world.stroke

    def gripper_close(self) -> None:
        self.world.sync()
        self.world.width_goal = 0.0

    def gripper_width(self) -> float:
        self.world.sync()
        return float(self.world.width)

    def stop(self) -> None:
        """Zero joint speed at once (the kinematic arm has no inertia)."""
        self.world.sync()
        self.world.qd_cmd = np.zeros(6)

    def close(self) -> None:
        self.stop()


class SimCamera:
    """The wrist camera of a :class:`SimWorld` (the :class:`~karl.robot.camera.Camera` protocol).

    Frames carry depth (with the depth noise of ``camera.toml`` unless ``noise=False``), the
    renderer's per-pixel geom ids (``geom_ids``: simulation only) and colour when ``rgb``.
    ``width``/``height`` override the configured image size (same field of view).
    """

    name = "sim"

    def __init__(
        self,
        world: SimWorld,
        *,
        rgb: bool = False,
        noise: bool | None = None,
        width: int | None = None,
        height: int | None = None,
    ) -> None:
        import dataclasses

        self.world = world
        cfg = world.camera_cfg
        if width is not None or height is not None:
            cfg = dataclasses.replace(cfg, width=width or cfg.width, height=height or cfg.height)
        self.cfg = cfg
        self.rgb = rgb
        self._cam = WristCamera(world.model, "wrist_cam", cfg, noise=noise)
        self._intr = CameraIntrinsics(cfg.width, cfg.height, cfg.K, cfg.near, cfg.far, "sim")
        self._T_flange_cam = model_T_flange_cam(world.model, world.info)
        #: Target name → geom ids of its pixels (the sim-only segmentation perception reads them).
        self.segmentation_targets = {world.obj.name: object_geom_ids(world.model, world.info.object_body)}

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intr

    @property
    def T_flange_cam(self) -> np.ndarray:
        return self._T_flange_cam.copy()

    def read(self) -> RgbdFrame:
        w = self.world
        w.sync()
        frame = self._cam.render(w.data, rgb=self.rgb, rng=w.rng)
        frame.T_world_cam = None  # a live camera does not know its pose
        frame.t = w.t
        return frame

    def close(self) -> None:
        self._cam.close()
