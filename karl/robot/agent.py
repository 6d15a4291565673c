"""Perception → EKF → policy on live sensor data: the controller half of Algorithm 1, with no simulator.

:class:`LiveAgent` turns one reading of the robot (time, joint angles and speeds, gripper opening) and
one camera frame into a joint-velocity command and a gripper command.  It runs the same stages as
:class:`karl.task.env.BatchedEnv` does for the controller (perception, EKF, estimate, grasp selection,
observation, policy, premature-grasp guard), on measurements instead of simulator state:

1. frames from the joint state: ``T_world_tcp``, ``T_world_cam = T_world_base · FK(q) · T_flange_cam``
   and the gripper keypoints ``P_g`` (:func:`karl.sim.arm_frames.arm_frames`, the UR5e DH chain);
2. perception on the frame (language target → mask → registration, then tracking; seeded
   re-registration with the EKF mean after a loss): the first pose initialises the EKF;
3. EKF predict over the measured time step and update with the fresh pose; while there is none the
   estimate is the EKF belief (KARL) or the last seen pose (EARL), as the policy was trained;
4. grasp selection on the estimate, keypoint errors, the observation (layout of the policy);
5. the controller's action in [−1, 1]: joint speeds ``action[:6] · joint_speed`` (rad/s, the profile's
   scale; the safety layer limits them) and a closure request ``action[6] > close_threshold``;
6. the grasp event, judged by the gripper's measured opening (there is no physics judge on hardware):
   ``OPEN → CLOSING`` (the 2F-85's closing time; the policy keeps acting) ``→ SETTLE → LIFT → HOLD →
   DONE`` while the opening stays above ``hold_min_opening``, else ``→ REOPENING → OPEN``.  The settle,
   lift (straight up by ``lift_height`` at the profile's TCP speed) and hold are scripted.

Everything the agent computes is a function of its inputs (no clock, no random numbers), so a
recorded session replays to the same commands (:mod:`karl.robot.replay`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from karl.errors import KarlError
from karl.geometry import make_T
from karl.geometry.jit import mat_to_quat_batch
from karl.objects.spec import ObjectSpec
from karl.perception.camera import RgbdFrame
from karl.sim.arm_frames import arm_frames
from karl.sim.config import load_robot_config
from karl.task.config import EnvConfig
from karl.task.kernels import grasp_errors
from karl.task.observation import build_observation

PHASES = ("open", "closing", "settle", "lift", "hold", "reopening", "done")
#: Gripper commands of :class:`AgentStep`.
GRIPPER_KEEP, GRIPPER_CLOSE, GRIPPER_OPEN = 0, 1, -1
#: P gain (1/s) of the scripted lift towards its goal height (as the env's lift).
LIFT_GAIN = 4.0
#: m below the lift goal that counts as reached.
LIFT_TOLERANCE = 0.003

#: ``act(agent, obs (1, obs_dim)) -> action (1, 7)``: the controller (policy or PBVS, which reads the
#: agent's state as it reads a simulator's: ``T_world_tcp()``, ``T_world_obj_est``, ``T_obj_target``,
#: ``ekf``).
Act = Callable[["LiveAgent", np.ndarray], np.ndarray]


@dataclass(frozen=True)
class AgentStep:
    """One decision of the agent.

    Attributes:
        qd: (6,) commanded joint speeds, rad/s, before the safety layer.
        gripper: :data:`GRIPPER_CLOSE`, :data:`GRIPPER_OPEN` or :data:`GRIPPER_KEEP`.
        phase: the grasp event's phase after this step (:data:`PHASES`).
        status: perception status of this frame (``not_detected`` before the first detection).
        has_pose: perception gave a fresh pose this frame.
        pose_age_s: s since the last fresh pose (inf before the first).
        action: (7,) controller action in [−1, 1] (zeros while not yet registered).
        dist: mean gripper-keypoint distance to the selected grasp, m (NaN before registration).
    """

    qd: np.ndarray
    gripper: int
    phase: str
    status: str
    has_pose: bool
    pose_age_s: float
    action: np.ndarray
    dist: float

    @property
    def done(self) -> bool:
        return self.phase == "done"


#: Mask sources of a live session's perception: ``sensor`` (from the depth: table plane, robot model,
#: clusters, model fit; what a real camera uses) or ``gt`` (the renderer's segmentation: simulated
#: cameras only, for comparison).
LIVE_MASKS = ("sensor", "gt")


class LivePerception:
    """Perception of a live camera: the rendered pipeline (language → mask → registration → tracking)
    plus, for the sensor mask, the robot model it removes from each frame, posed by the measured joint
    state (:meth:`observe_robot`, called by :class:`LiveAgent` before every frame)."""

    def __init__(self, inner, view=None) -> None:
        self.inner, self.view = inner, view

    @property
    def mask(self) -> str:
        return "gt" if self.view is None else "sensor"

    def observe_robot(self, q: np.ndarray, opening: float) -> None:
        """The robot's joint angles (6,) rad and gripper opening (m) at the next frame."""
        if self.view is not None:
            self.view.set_state(q, opening)

    def start(self, frame: RgbdFrame, text: str):
        return self.inner.start(frame, text)

    def step(self, frame: RgbdFrame, prior_T_world_obj: np.ndarray | None = None):
        return self.inner.step(frame, prior_T_world_obj=prior_T_world_obj)

    def close(self) -> None:
        if self.view is not None:
            self.view.close()


def make_perception(
    obj: ObjectSpec,
    camera: Mapping,
    *,
    mask: str = "sensor",
    seed: int = 0,
) -> LivePerception:
    """The perception of a live session from its camera description (a session header's ``camera``:
    ``intrinsics``, ``T_flange_cam``, and ``segmentation_targets`` for a simulated camera).

    ``mask``: ``sensor`` (default; the mask from the depth, with the robot rendered from its MuJoCo model
    at the measured joint state by :class:`~karl.robot.robot_view.RobotModelView` with the camera's
    intrinsics and calibrated mount) or ``gt`` (the renderer's segmentation, which only a simulated camera
    has).  ``seed`` seeds the sensor segmenter's RANSAC.
    """
    from karl.errors import UnknownNameError
    from karl.perception.rendered import RenderedPerception
    from karl.robot.camera import CameraIntrinsics

    if mask not in LIVE_MASKS:
        raise UnknownNameError("mask source", mask, LIVE_MASKS)
    targets = camera.get("segmentation_targets")
    if mask == "gt":
        if targets is None:
            raise KarlError(
                "--mask gt needs the renderer's segmentation, which only the simulated camera has: "
                "use --mask sensor with a real camera"
            )
        return LivePerception(RenderedPerception(obj, {k: np.asarray(v, np.int32) for k, v in targets.items()}))
    from karl.perception.depth_segmentation import DepthMaskTracker
    from karl.robot.robot_view import RobotModelView
    from karl.sim.config import load_camera_config

    i = camera["intrinsics"]
    intr = CameraIntrinsics(int(i["width"]), int(i["height"]), np.asarray(i["K"], float), float(i["near"]),
                            float(i["far"]), str(i.get("model", "")))
    view = RobotModelView(obj, intr, np.asarray(camera["T_flange_cam"], float))
    masks = DepthMaskTracker(obj, view, noise=load_camera_config().depth_noise, seed=seed)
    return LivePerception(RenderedPerception(obj, masks=masks), view)


class LiveAgent:
    """The controller of a live session (module docstring).

    Args:
        obj: the target object, with its grasp pool.
        request: the text the language stage resolves (``"grab the soda can"``).
        perception: an object with ``start(frame, text) -> Detection`` and
            ``step(frame, prior_T_world_obj) -> PerceptionStep`` (:func:`make_perception`).
        act: the controller (:data:`Act`).
        cfg: env settings the policy was trained with (control rate, pose source while lost, lost target,
            grasp guard, observation layout, close threshold, settle / lift / hold).
        T_flange_cam: (4, 4) camera mount.
    """

    n = 1  # the controllers read one "env"

    def __init__(
        self, obj: ObjectSpec, request: str, perception, act: Act, cfg: EnvConfig, T_flange_cam: np.ndarray
    ) -> None:
        from karl.estimation.batched import BatchedPoseEKF
        from karl.estimation.gating import grasp_allowed_for
        from karl.grasping.select import BatchedGraspSelector
        from karl.sim.robot import gripper_geometry
        from karl.task.env import ENV_GRASP_SELECTION

        if len(obj.T_obj_grasp) == 0:
            raise KarlError(f"object {obj.name!r} has no grasp pool: generate one with `karl grasps`")
        self.obj, self.request, self.perception, self._act, self.cfg = obj, request, perception, act, cfg
        rc = load_robot_config()
        self.profile = rc.limits(cfg.limit_profile)
        arm = rc.arm
        self.q_lower, self.q_upper = np.asarray(arm.lower), np.asarray(arm.upper)
        self.qvel_limit = np.asarray(arm.velocity_limit)
        self.base_pos = np.asarray(arm.base_pos, float)
        #: rad/s per unit of joint action (the profile's joint speed, as in training).
        self.cmd_scale = np.asarray(self.profile.joint_speed, float)
        geo = gripper_geometry()
        self.T_tool0_tcp = make_T(geo.tcp, np.eye(3))  # the gripper base frame is the flange frame
        self.T_flange_cam = np.asarray(T_flange_cam, float)
        self.kp_tool0 = np.asarray(geo.keypoints, float)
        self.kp_tcp = self.kp_tool0 - geo.tcp
        g = rc.gripper
        self.closing_time = g.stroke / g.speed
        self.hold_min_opening = g.hold_min_opening
        self._selector = BatchedGraspSelector(np.asarray(obj.T_obj_grasp, float), ENV_GRASP_SELECTION)
        self._grasp_allowed = grasp_allowed_for
        self.ekf = BatchedPoseEKF(1)
        # state (shapes as the env's, one row)
        self.q = np.zeros((1, 6))
        self.qvel = np.zeros((1, 6))
        self.T_world_obj_est = np.eye(4)[None].copy()
        self.T_obj_target = np.asarray(obj.T_obj_grasp[0], float)[None].copy()
        self.grasp_idx = np.full(1, -1)
        self.P_o = np.zeros((1, 4, 3))
        self.P_o_prev = np.zeros((1, 4, 3))
        self.dist = np.full(1, np.nan)
        self.lost_time = np.full(1, np.inf)
        self.phase = "open"
        self.phase_t = 0.0
        self.closures = 0
        self.premature = 0
        self.started = False
        self.registered = False
        self._t_prev: float | None = None
        self._lift_z_goal = 0.0
        self._frames = None

    # -------------------------------------------------------------- views the controllers read
    def T_world_tcp(self) -> np.ndarray:
        """(1, 4, 4) TCP pose of the last step's joint state."""
        return self._frames[1]

    # -------------------------------------------------------------- the step
    def step(
        self, t: float, q: np.ndarray, qd: np.ndarray, gripper_width: float, frame: RgbdFrame
    ) -> AgentStep:
        """One control step at robot time ``t`` (s) from joint angles ``q`` (6,) rad, joint speeds ``qd``
        (6,) rad/s, the gripper's opening (m) and the camera frame taken with them."""
        self.q = np.asarray(q, float).reshape(1, 6)
        self.qvel = np.asarray(qd, float).reshape(1, 6)
        dt = 0.0 if self._t_prev is None else float(t - self._t_prev)
        self._t_prev = float(t)
        self._frames = frames = arm_frames(
            self.q, self.base_pos, self.T_tool0_tcp, self.T_flange_cam, self.kp_tool0
        )
        frame = dataclasses.replace(frame, T_world_cam=frames[2][0])
        observe = getattr(self.perception, "observe_robot", None)
        if observe is not None:  # the sensor mask renders the robot where it is now
            observe(self.q[0], float(gripper_width))
        if not self.started:
            det = self.perception.start(frame, self.request)
            if not det.ok:
                return self._idle("not_detected")
            self.started = True
        prior = self.ekf.T_world_obj[0] if self.ekf.initialized[0] else None
        ps = self.perception.step(frame, prior_T_world_obj=prior)
        has_pose = ps.T_world_obj is not None
        T_meas = np.asarray(ps.T_world_obj, float)[None] if has_pose else np.eye(4)[None]
        if not self.registered:
            if not has_pose:
                return self._idle(ps.status)
            self._register(T_meas)
        else:
            self._estimate(T_meas, has_pose, dt)
        obs = build_observation(
            frames[3],
            self.P_o,
            self.P_o_prev,
            self.q,
            self.qvel,
            np.array([self.closed]),
            self.q_lower,
            self.q_upper,
            self.qvel_limit,
            layout=self.cfg.obs_layout,
            pos_sigma3=self.ekf.pos_sigma3 if self.cfg.obs_layout >= 2 else None,
            lost_time=self.lost_time,
        )
        a = np.asarray(self._act(self, obs), float).reshape(-1)[:7]
        a = np.clip(np.nan_to_num(a, nan=0.0), -1.0, 1.0)
        qd_cmd, grip = self._grasp_event(a, frames[1][0], gripper_width, dt)
        return AgentStep(
            qd_cmd, grip, self.phase, ps.status, has_pose, float(self.lost_time[0]), a, float(self.dist[0])
        )

    @property
    def closed(self) -> bool:
        """The gripper is commanded closed (the observation's ``b``)."""
        return self.phase not in ("open", "reopening")

    def _idle(self, status: str) -> AgentStep:
        return AgentStep(
            np.zeros(6),
            GRIPPER_KEEP,
            self.phase,
            status,
            False,
            float(self.lost_time[0]),
            np.zeros(7),
            float(self.dist[0]),
        )

    def _motion_box(self) -> tuple[np.ndarray, np.ndarray]:
        """``(lower (3,), upper (3,))`` m, world frame: where the object can be (the config's workspace,
        floor raised by the object's rest height), the box the EKF keeps its coasting mean in."""
        from karl.sim.config import load_workspaces
        from karl.sim.motion import motion_box

        return motion_box(load_workspaces()[self.cfg.workspace], self.obj.rest_height)

    def _register(self, T_world_obj: np.ndarray) -> None:
        """First pose: EKF, estimate, grasp, keypoints (the env's initial registration)."""
        self.ekf.reset(np.arange(1), T_world_obj)
        self.ekf.set_bounds(None, *self._motion_box())
        self.T_world_obj_est = T_world_obj.copy()
        self._select_grasp()
        self._update_errors()
        self.P_o_prev = self.P_o.copy()
        self.lost_time[:] = 0.0
        self.registered = True

    def _estimate(self, T_meas: np.ndarray, has_pose: bool, dt: float) -> None:
        """EKF predict + update, the estimate while lost, grasp selection and keypoint errors."""
        ekf = self.ekf
        ekf.predict(max(dt, 1e-6))
        ekf.update(T_meas[:, :3, 3], mat_to_quat_batch(T_meas), np.array([has_pose]))
        self.lost_time = np.where(has_pose, 0.0, self.lost_time + dt)
        if has_pose:
            self.T_world_obj_est = T_meas
        elif self.cfg.lost_pose_source == "ekf":
            self.T_world_obj_est = ekf.T_world_obj.copy()
        self._select_grasp()
        self.P_o_prev = self.P_o
        self._update_errors()
        if self.cfg.lost_target == "view" and not has_pose and self.lost_time[0] > self.cfg.tracker_bridge_s:
            # KARL's recovery view: the grasp backed off along its approach by 8 cm + 2 · 3σ (≤ 25 cm)
            sigma = float(np.nan_to_num(ekf.pos_sigma3[0], nan=0.25, posinf=0.25))
            T_back = np.eye(4)
            T_back[2, 3] = -float(np.clip(0.08 + 2.0 * sigma, 0.08, 0.25))
            self.P_o, self.dist, _ = grasp_errors(
                self.T_world_obj_est,
                self.T_obj_target @ T_back,
                self.kp_tcp,
                self._frames[3],
                self._frames[1],
            )

    def _select_grasp(self) -> None:
        gi, T_target = self._selector(self.T_world_obj_est, self._frames[1], self.grasp_idx)
        if gi[0] >= 0:
            self.T_obj_target, self.grasp_idx = T_target, gi

    def _update_errors(self) -> None:
        self.P_o, self.dist, _ = grasp_errors(
            self.T_world_obj_est, self.T_obj_target, self.kp_tcp, self._frames[3], self._frames[1]
        )

    # -------------------------------------------------------------- the grasp event
    def _grasp_event(
        self, a: np.ndarray, T_world_tcp: np.ndarray, width: float, dt: float
    ) -> tuple[np.ndarray, int]:
        """Advance the phases; returns (joint speeds (6,) rad/s, gripper command)."""
        qd = a[:6] * self.cmd_scale
        self.phase_t += dt
        cfg, ph = self.cfg, self.phase
        if ph == "open":
            if cfg.lost_control == "look_at" and self.lost_time[0] > cfg.tracker_bridge_s:
                return self._look_at_command(), GRIPPER_KEEP  # look for the object; no closure while lost
            if a[6] > cfg.close_threshold:
                stale = self.lost_time[0] > self.ekf.cfg.grasp_guard.fresh_s
                allowed = bool(self._grasp_allowed(self.ekf)[0]) or not stale
                if cfg.grasp_guard and not allowed:
                    self.premature += 1
                else:
                    self.premature += int(stale)
                    self.closures += 1
                    return qd, self._enter("closing", GRIPPER_CLOSE)
            return qd, GRIPPER_KEEP
        if ph == "closing":
            if self.phase_t >= self.closing_time - 1e-9:
                if width > self.hold_min_opening:
                    return np.zeros(6), self._enter("settle", GRIPPER_KEEP)
                return qd, self._enter("reopening", GRIPPER_OPEN)
            return qd, GRIPPER_KEEP
        if ph == "settle":
            if self.phase_t >= cfg.settle_time - 1e-9:
                self._lift_z_goal = float(T_world_tcp[2, 3]) + cfg.lift_height
                self._enter("lift", GRIPPER_KEEP)
                return self._lift_command(T_world_tcp), GRIPPER_KEEP
            return np.zeros(6), GRIPPER_KEEP
        if ph == "lift":
            reached = T_world_tcp[2, 3] >= self._lift_z_goal - LIFT_TOLERANCE
            if reached or self.phase_t >= 3.0 * cfg.lift_height / self.profile.tcp_speed + 0.5:
                return np.zeros(6), self._enter("hold", GRIPPER_KEEP)
            return self._lift_command(T_world_tcp), GRIPPER_KEEP
        if ph == "hold":
            if self.phase_t >= cfg.hold_time - 1e-9:
                if width > self.hold_min_opening:
                    return np.zeros(6), self._enter("done", GRIPPER_KEEP)
                return np.zeros(6), self._enter("reopening", GRIPPER_OPEN)
            return np.zeros(6), GRIPPER_KEEP
        if ph == "reopening":
            if self.phase_t >= self.closing_time - 1e-9:
                self._enter("open", GRIPPER_KEEP)
            return qd, GRIPPER_KEEP
        return np.zeros(6), GRIPPER_KEEP  # done: hold still

    def _enter(self, phase: str, gripper: int) -> int:
        self.phase, self.phase_t = phase, 0.0
        return gripper

    def _look_at_command(self) -> np.ndarray:
        """Joint speeds (6,) rad/s of the look-at servo (``lost_control = "look_at"``): the wrist camera turned
        onto the EKF mean at a standoff widening with its 3σ radius, as in the env."""
        from karl.estimation.recovery import look_at_joint_velocities

        _, T_world_tcp, T_world_cam, _ = self._frames
        return look_at_joint_velocities(self.q, self.T_tool0_tcp, T_world_cam, T_world_tcp[:, :3, 3], self.ekf.p,
                                        self.ekf.v, self.ekf.pos_sigma3, self.cfg.look_at_gains())[0]

    def _lift_command(self, T_world_tcp: np.ndarray) -> np.ndarray:
        """Joint speeds (rad/s) moving the TCP straight up towards the lift goal, orientation held."""
        from karl.sim.grasp_physics import dls_joint_velocity

        vz = float(np.clip(LIFT_GAIN * (self._lift_z_goal - T_world_tcp[2, 3]), 0.0, self.profile.tcp_speed))
        return dls_joint_velocity(self.q[0], np.array([0.0, 0.0, vz, 0.0, 0.0, 0.0]))
