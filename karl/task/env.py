"""The batched eye-on-hand simulation: N envs stepped together in kinematic mode.

:class:`BatchedEnv` holds all per-env state as (N, ...) numpy arrays and one ``MjData``
per env sharing one ``MjModel``.  It has no auto-reset; :class:`~karl.task.vec_env.KarlVecEnv`
(SB3) and :class:`~karl.task.gym_env.KarlEnv` (gymnasium) are thin views on it.

One control step (``dt = 1 / control_hz``):

1. Arm: commanded joint speeds ``a[:, :6] · command_scale`` (rad/s) are followed within the
   UR5e acceleration limit, integrated, and clipped to the joint limits.
2. Gripper: ``a[:, 6] > close_threshold`` closes (latched).  A closure *succeeds* when every gripper
   keypoint is within ``close_distance`` of the grasp keypoints of the true object pose and
   the arm is nearly still (and, with ``physics_check``, when MuJoCo physics confirms the
   object is held after a 10 cm lift).  A failed closure reopens after ``reopen_delay``
   (KARL's grasp-failure recovery); after ``max_grasp_attempts`` failures the episode ends.
3. Object: the scripted motion advances.
4. Kinematics: flange poses from the UR5e DH chain for all envs at once (numpy); TCP,
   keypoints and camera are fixed offsets read from the MuJoCo model.
5. Collisions: MuJoCo ``mj_kinematics`` + ``mj_collision`` per env; any robot contact other
   than the fingers touching the object counts (fingers are tested at their open position).
6. Perception (oracle, :mod:`karl.perception.oracle`): visibility from the camera frustum,
   depth range and, with obstacles, occlusion rays; the pose with the noise calibrated from
   the rendered pipeline; the EKF is updated with it.  While the object is out of view the
   observation uses the EKF belief (KARL) or the last seen pose (EARL), per
   ``lost_pose_source``.
7. Reward (the eight terms), termination, truncation at ``episode_time``.

Termination vs truncation: success, collision (if ``terminate_on_collision``), view lost
longer than ``view_loss_reset_after`` and exhausted grasp attempts *terminate*; running out
of time *truncates* (PPO bootstraps on it).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np
from threadpoolctl import threadpool_limits

from karl.task.observation import OBS_DIM, build_observation
from karl.task.rewards import DEFAULT_WEIGHTS, TERM_NAMES, RewardInputs, RewardTable, RewardWeights
from karl.errors import KarlError
from karl.geometry import invert, make_T, transform_points
from karl.geometry.jit import make_T_batch, mat_to_quat_batch, njit
from karl.grasping.select import BatchedGraspSelector, GraspSelectionConfig
from karl.objects.spec import ObjectSpec
from karl.perception.oracle import OracleNoise, oracle_observe
from karl.sim.collisions import CollisionWorker, collide_batch
from karl.sim.config import SceneConfig, get_motion, get_workspace, load_camera_config, load_robot_config
from karl.task.config import EnvConfig
from karl.sim.motion import ObjectMotion
from karl.sim.scene import build_scene
from karl.sim.arm_frames import arm_frames
from karl.task.kernels import SYMMETRY_CODES, closure_errors, grasp_errors

#: Grasp selection in the env: every grasp of an object inside the workspaces is within the
#: UR5e's reach and above the table by construction, so only approaches from below (more than
#: asin(0.3) ≈ 17.5° above horizontal) are ruled out.  The shipped policies were trained with
#: exactly this rule; stricter reachability changes their targets mid-approach.
ENV_GRASP_SELECTION = GraspSelectionConfig(
    max_approach_up_deg=17.5, min_tcp_height=-1.0, min_palm_height=-1.0, reach_radius=10.0
)

#: Episode outcome codes (``BatchedEnv.outcome``).
OUTCOME_RUNNING = 0
OUTCOME_SUCCESS = 1
OUTCOME_TIMEOUT = 2
OUTCOME_COLLISION = 3
OUTCOME_TRACKING = 4
OUTCOME_GRASP_FAIL = 5
OUTCOME_NAMES = {
    OUTCOME_RUNNING: "running",
    OUTCOME_SUCCESS: "success",
    OUTCOME_TIMEOUT: "timeout",
    OUTCOME_COLLISION: "collision",
    OUTCOME_TRACKING: "tracking_failure",
    OUTCOME_GRASP_FAIL: "grasp_failure",
}

def _resolve_object(name: str) -> ObjectSpec:
    """Object by registry name or alias (primitives ``box``/``cylinder``/``sphere`` always exist)."""
    try:
        from karl.objects.registry import load_object
    except ImportError:  # registry not installed: primitives only
        from karl.objects.spec import primitive_object as load_object
    return load_object(name)


@njit
def _clean_actions(a: np.ndarray) -> np.ndarray:
    """Actions clipped to [−1, 1], NaN → 0 (as ``np.clip(np.nan_to_num(a), -1, 1)``), a new array."""
    out = np.empty_like(a)
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            x = a[i, j]
            out[i, j] = 0.0 if x != x else min(max(x, -1.0), 1.0)
    return out


#: External perception for :meth:`BatchedEnv.step`: (sim, T_world_cam (N, 4, 4)) → (T_meas, has_pose).
Perceive = Callable[["BatchedEnv", np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass
class StepResult:
    """Arrays returned by :meth:`BatchedEnv.step` (N envs)."""

    obs: np.ndarray  # (N, 49) float32
    reward: np.ndarray  # (N,) float32
    terminated: np.ndarray  # (N,) bool
    truncated: np.ndarray  # (N,) bool
    terms: dict[str, np.ndarray]  # weighted reward terms (N,)


class BatchedEnv:
    """N kinematic-mode eye-on-hand envs sharing one ``MjModel``.

    Args:
        num_envs: number of envs (≥ 1).
        cfg: environment settings.
        reward_weights: weights of the eight reward terms.
        seed: seed of the env-owned random generator.
        obj: the target object (default: resolved from ``cfg.object``).
    """

    def __init__(
        self,
        num_envs: int,
        cfg: EnvConfig | None = None,
        reward_weights: RewardWeights | None = None,
        seed: int | None = 0,
        obj: ObjectSpec | None = None,
    ) -> None:
        if not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise KarlError(f"number of envs must be a positive integer (got {num_envs!r})")
        from karl.task.config import load_env_config

        self.cfg = cfg or load_env_config()
        self.n = int(num_envs)
        self.robot_cfg = load_robot_config()
        self.cam_cfg = load_camera_config()
        self.obj = obj or _resolve_object(self.cfg.object)
        self.workspace = get_workspace(self.cfg.workspace)
        self.rng = np.random.default_rng(seed)
        self.reward_table = RewardTable(reward_weights or DEFAULT_WEIGHTS)
        self._configure_motions()

        self.model, self.info = build_scene(
            self.obj, SceneConfig(object=self.obj.name, scene=self.cfg.scene, visual=False), mode="kinematic"
        )
        self.data = mujoco.MjData(self.model)  # scratch for the MuJoCo pass, one env at a time
        self._qpos = np.tile(self.info.home_qpos, (self.n, 1))
        self._init_frames()
        self._init_collision_tables()

        arm = self.robot_cfg.arm
        self.q_lower = np.asarray(arm.lower)
        self.q_upper = np.asarray(arm.upper)
        self.qvel_limit = np.asarray(arm.velocity_limit)
        self.cmd_scale = np.asarray(arm.command_scale)
        self.acc_limit = np.asarray(arm.acceleration_limit)
        self.home = np.asarray(arm.home)
        self.base_pos = np.asarray(arm.base_pos)

        n = self.n
        self.q = np.tile(self.home, (n, 1))
        self.qvel = np.zeros((n, 6))
        self.closed = np.zeros(n, bool)
        self.reopen_timer = np.zeros(n)
        self.attempts = np.zeros(n, int)
        self.steps = np.zeros(n, int)
        self.lost_time = np.zeros(n)
        self.blackout = np.zeros((n, 2))  # start, end (s)
        self.motion = ObjectMotion(n, self.workspace, self.obj.rest_height)
        self.motion_id = np.zeros(n, int)
        self.grasp_idx = np.full(n, -1)
        self.T_obj_target = np.tile(np.eye(4), (n, 1, 1))  # selected grasp (flip resolved), object frame
        self.T_world_obj_est = np.tile(np.eye(4), (n, 1, 1))
        self.P_o = np.zeros((n, 4, 3))
        self.P_o_prev = np.zeros((n, 4, 3))
        self.dist = np.zeros(n)
        self.rot_err = np.zeros(n)
        self.visible = np.ones(n, bool)
        self.collision = np.zeros(n, bool)
        self.outcome = np.zeros(n, int)
        self.success = np.zeros(n, bool)
        self.time_to_grasp = np.full(n, np.nan)
        self.ever_lost = np.zeros(n, bool)
        self._obs = np.zeros((n, OBS_DIM), np.float32)
        self._P_g_cache = np.zeros((n, 4, 3))
        #: Weighted reward terms summed over the running episode, (8, N) in ``TERM_NAMES`` order.
        self.episode_term_sums = np.zeros((len(TERM_NAMES), n))
        #: The same as ``{term name: (N,) row view}``.
        self.episode_terms = dict(zip(TERM_NAMES, self.episode_term_sums))
        from karl.estimation.batched import BatchedPoseEKF

        self.ekf = BatchedPoseEKF(n)
        self.oracle_noise = OracleNoise(n, self.rng)
        oc = self.oracle_noise.cfg
        # noise-free oracle for ``oracle_noise = false``: no bias either
        self._oracle_cfg = oc if self.cfg.oracle_noise else dataclasses.replace(oc, pos_bias_cam=(0.0, 0.0, 0.0))
        self._physics = None
        # The step's small batched products are fastest on one BLAS thread, and the second core
        # belongs to the collision worker: an idle OpenBLAS thread spinning on it would slow both.
        self._blas_limit = threadpool_limits(1, user_api="blas")
        self.reset(np.arange(n))

    # ------------------------------------------------------------------ set-up
    def _configure_motions(self) -> None:
        """Motion patterns and their probabilities from ``cfg.motions``."""
        names = list(self.cfg.motions)
        probs = np.array([self.cfg.motions[m] for m in names], float)
        self._motion_probs = probs / probs.sum()
        self._motion_cdf = np.cumsum(self._motion_probs)
        self._motions = [get_motion(m) for m in names]

    def _init_frames(self) -> None:
        """Fixed offsets from the flange (``tool0``) read off the model at home."""
        m, d = self.model, mujoco.MjData(self.model)
        d.qpos[:] = self.info.home_qpos
        mujoco.mj_forward(m, d)  # (mj_kinematics alone does not place cameras)
        sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tool0")
        T_world_tool0 = make_T(d.site_xpos[sid], d.site_xmat[sid].reshape(3, 3))
        T_tool0_world = invert(T_world_tool0)
        T_world_tcp = make_T(d.site_xpos[self.info.tcp_site], d.site_xmat[self.info.tcp_site].reshape(3, 3))
        self.T_tool0_tcp = T_tool0_world @ T_world_tcp
        cam = self.info.camera
        T_world_camgl = make_T(d.cam_xpos[cam], d.cam_xmat[cam].reshape(3, 3))
        # OpenCV camera convention (x right, y down, z forward) from MuJoCo's (x right, y up, −z forward).
        self.T_tool0_cam = T_tool0_world @ T_world_camgl @ np.diag([1.0, -1.0, -1.0, 1.0])
        kp_world = d.site_xpos[self.info.keypoint_sites]
        self.kp_tool0 = transform_points(T_tool0_world, kp_world)  # (4, 3)
        self.kp_tcp = transform_points(invert(self.T_tool0_tcp), self.kp_tool0)  # (4, 3)
        self.T_obj_grasp = np.asarray(self.obj.T_obj_grasp, float)  # (G, 4, 4) grasp pool
        self._selector = BatchedGraspSelector(self.T_obj_grasp, ENV_GRASP_SELECTION)
        self.kp_obj = np.asarray(self.obj.keypoints_obj, float)
        self._symmetry = SYMMETRY_CODES[self.obj.symmetric]

    def _init_collision_tables(self) -> None:
        info = self.info
        self._is_robot = info.geom_is_robot
        self._is_pad = info.geom_is_pad
        self._is_obj = info.geom_is_object
        self._has_obstacles = info.obstacle_geoms.size > 0
        # A collision worker process overlaps MuJoCo with the numpy work (not with obstacles:
        # their occlusion rays are cast inside this process's MuJoCo pass).
        self._worker: CollisionWorker | None = None
        if self.cfg.collision_worker and not self._has_obstacles:
            self._worker = CollisionWorker(self.obj, self.cfg.scene, self.n, self.model.nq)

        self._ray_group = np.array([1, 0, 0, 0, 0, 0], dtype=np.uint8)  # static world only

    def seed(self, seed: int | None) -> None:
        """Re-seed every random stream the sim owns (motions, starts, oracle noise)."""
        self.rng = np.random.default_rng(seed)
        self.oracle_noise.rng = self.rng

    # ------------------------------------------------------------------ reset
    def reset(self, idx: np.ndarray) -> np.ndarray:
        """Reset envs ``idx`` (others untouched); returns the full (N, 49) observation."""
        idx = np.asarray(idx, dtype=int).reshape(-1)
        k = idx.size
        if k == 0:
            return self._obs
        cfg, rng = self.cfg, self.rng
        q = np.tile(self.home, (k, 1))
        if cfg.start == "center":
            q += rng.normal(0.0, 0.03, (k, 6))
        elif cfg.start == "random":
            q += rng.uniform(-cfg.start_noise, cfg.start_noise, (k, 6))
        self.q[idx] = q
        self.qvel[idx] = 0.0
        self.closed[idx] = False
        self.reopen_timer[idx] = 0.0
        self.attempts[idx] = 0
        self.steps[idx] = 0
        self.lost_time[idx] = 0.0
        self.outcome[idx] = OUTCOME_RUNNING
        self.success[idx] = False
        self.time_to_grasp[idx] = np.nan
        self.ever_lost[idx] = False
        self.episode_term_sums[:, idx] = 0.0
        mid = np.minimum(np.searchsorted(self._motion_cdf, rng.random(k), side="right"), len(self._motions) - 1)
        self.motion_id[idx] = mid
        self.motion.reset_mixed(idx, self._motions, mid, rng)
        if cfg.object_start == "near":
            self._place_near(idx)
        has_bo = rng.random(k) < cfg.blackout_prob
        start = rng.uniform(*cfg.blackout_start, k)
        dur = rng.uniform(*cfg.blackout_time, k)
        self.blackout[idx, 0] = np.where(has_bo, start, np.inf)
        self.blackout[idx, 1] = np.where(has_bo, start + dur, np.inf)
        # kinematics + initial registration (oracle)
        frames = self._frames(idx)
        T_world_obj = make_T_batch(self.motion.p_world_obj[idx], self.motion.q_world_obj[idx])
        self.oracle_noise.reset(idx)
        T_meas, _ = self._observe(idx, T_world_obj, frames[2], None)
        self._register(idx, T_meas, frames)
        self.visible[idx] = True
        return self._obs

    def set_estimate(self, idx: np.ndarray, T_world_obj: np.ndarray) -> None:
        """Initial registration of envs ``idx``: EKF, pose estimate, target grasp, keypoints."""
        idx = np.asarray(idx, dtype=int).reshape(-1)
        self._register(idx, T_world_obj, self._frames(idx))

    def _register(self, idx: np.ndarray, T_world_obj: np.ndarray, frames: tuple) -> None:
        _, T_world_tcp, _, P_g = frames
        self.ekf.reset(idx, T_world_obj)
        self.T_world_obj_est[idx] = T_world_obj
        self.grasp_idx[idx] = -1
        self.T_obj_target[idx] = self.T_obj_grasp[0]  # until a reachable grasp exists
        self._select_grasp(idx, T_world_tcp)
        P_o, self.dist[idx], self.rot_err[idx] = grasp_errors(
            self.T_world_obj_est[idx], self.T_obj_target[idx], self.kp_tcp, P_g, T_world_tcp
        )
        self.P_o[idx] = P_o
        self.P_o_prev[idx] = P_o
        self._P_g_cache[idx] = P_g
        self._write_obs(idx)

    def _place_near(self, idx: np.ndarray) -> None:
        """Stage-0 start: object close below the camera's view, still inside the workspace."""
        p = self._frames(idx)[1][:, :3, 3].copy()
        r = self.cfg.near_radius
        p[:, :2] += self.rng.uniform(-r, r, (idx.size, 2))
        lo, hi = self.motion.lower, self.motion.upper
        p = np.clip(p, lo, hi)
        planar = self.motion.planar[idx]
        p[planar, 2] = lo[2]
        p[~planar, 2] = self.rng.uniform(lo[2], min(hi[2], lo[2] + 0.15), (~planar).sum())
        self.motion.p_world_obj[idx] = p

    # ------------------------------------------------------------------ helpers
    def _frames(self, idx: np.ndarray | slice = slice(None)):
        """``(T_world_tool0, T_world_tcp, T_world_cam, P_g)`` of envs ``idx`` (:func:`arm_frames`)."""
        return arm_frames(self.q[idx], self.base_pos, self.T_tool0_tcp, self.T_tool0_cam, self.kp_tool0)

    def _select_grasp(self, idx: np.ndarray | slice, T_world_tcp: np.ndarray) -> None:
        """``SelectBestGrasp`` on the estimated object pose (:class:`karl.grasping.BatchedGraspSelector`):
        nearest reachable pool grasp, flip-symmetric, with hysteresis.  Envs where no grasp is
        reachable keep their previous target."""
        gi, T_target = self._selector(self.T_world_obj_est[idx], T_world_tcp, self.grasp_idx[idx])
        ok = gi >= 0
        self.T_obj_target[idx] = np.where(ok[:, None, None], T_target, self.T_obj_target[idx])
        self.grasp_idx[idx] = np.where(ok, gi, self.grasp_idx[idx])

    def _observe(
        self, idx: np.ndarray | slice, T_world_obj: np.ndarray, T_world_cam: np.ndarray, occluded: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Oracle perception (:func:`karl.perception.oracle.oracle_observe`): the true pose with
        the calibrated, temporally correlated camera-frame noise, and the visibility flag."""
        noise = self.oracle_noise.e[idx] if self.cfg.oracle_noise else np.zeros((len(T_world_obj), 6))
        return oracle_observe(
            T_world_obj, T_world_cam, self.rng, keypoints_obj=self.kp_obj, occluded=occluded, noise=noise,
            cfg=self._oracle_cfg, camera_cfg=self.cam_cfg,
        )

    def _write_states(self, qpos: np.ndarray) -> None:
        """Kinematic states (arm joints, object pose; fingers open) into ``qpos`` (N, nq).

        Fingers stay at the open position for contact tests: in kinematic mode a closure is
        decided by the grasp test, and closed kinematic fingers would overlap the object."""
        qpos[:] = self.info.home_qpos
        qpos[:, self.info.arm_qpos_adr] = self.q
        oa = self.info.object_qpos_adr
        qpos[:, oa : oa + 3] = self.motion.p_world_obj
        qpos[:, oa + 3 : oa + 7] = self.motion.q_world_obj

    def _mujoco_pass(self, occlusion: tuple | None = None) -> np.ndarray:
        """Collisions of this step, in-process (and the occlusion rays, see :func:`collide_batch`)."""
        self._write_states(self._qpos)
        out = np.zeros(self.n, bool)
        return collide_batch(self.model, self.data, self._qpos, self._is_pad, self._is_obj, out, occlusion=occlusion)

    def _write_obs(self, idx: np.ndarray | None = None) -> None:
        """Observation rows ``idx`` (all when None) from the current state."""
        build_observation(
            self._P_g_cache, self.P_o, self.P_o_prev, self.q, self.qvel, self.closed, self.q_lower, self.q_upper,
            self.qvel_limit, out=self._obs, rows=idx,
        )

    # ------------------------------------------------------------------ step
    def step(self, action: np.ndarray, perceive: Perceive | None = None) -> StepResult:
        """Advance all envs by one control step.  ``action`` (N, 7) in [−1, 1].

        ``perceive`` replaces the oracle: called after the motion, kinematics and contacts of
        this step, it returns ``(T_world_obj_meas (N, 4, 4), has_pose (N,) bool)`` — e.g. the
        rendered perception pipeline of ``karl run``.
        """
        a = np.asarray(action)
        if a.shape != (self.n, 7):
            raise KarlError(f"action must have shape ({self.n}, 7), got {a.shape}")
        a = _clean_actions(np.ascontiguousarray(a, dtype=float))
        cfg, dt = self.cfg, self.cfg.dt
        # 1. arm
        qd_cmd = a[:, :6] * self.cmd_scale
        dv = np.clip(qd_cmd - self.qvel, -self.acc_limit * dt, self.acc_limit * dt)
        qvel = np.clip(self.qvel + dv, -self.qvel_limit, self.qvel_limit)
        q = self.q + qvel * dt
        at_lim = (q <= self.q_lower) | (q >= self.q_upper)
        self.q = np.clip(q, self.q_lower, self.q_upper)
        self.qvel = np.where(at_lim, 0.0, qvel)
        # 2. gripper command (latched; reopens after a failed attempt)
        self.reopen_timer = np.maximum(self.reopen_timer - dt, 0.0)
        reopen = self.closed & (self.reopen_timer <= 0) & ~self.success
        self.closed &= ~reopen
        close_now = (a[:, 6] > cfg.close_threshold) & ~self.closed
        # 3. object
        self.motion.step(dt, self.rng)
        self.steps += 1
        t = self.steps * dt
        # 4. kinematics
        _, T_world_tcp, T_world_cam, P_g = self._frames()
        self._P_g_cache = P_g
        T_world_obj = make_T_batch(self.motion.p_world_obj, self.motion.q_world_obj)
        # 5. perception (oracle) + EKF
        occluded = None
        if self._worker is not None:
            self._write_states(self._worker.qpos)
            self._worker.start()
        elif self._has_obstacles:  # occlusion rays on the way through the MuJoCo pass
            occluded = np.zeros((self.n, len(self.kp_obj)), bool)
            kp_world = transform_points(T_world_obj, self.kp_obj)
            self.collision = self._mujoco_pass((self.info.camera, kp_world, self.info.object_body, occluded))
        else:
            self.collision = self._mujoco_pass()
        in_blackout = (t >= self.blackout[:, 0]) & (t < self.blackout[:, 1])
        self.oracle_noise.sample()
        if perceive is None:
            T_meas, visible = self._observe(slice(None), T_world_obj, T_world_cam, occluded)
        else:
            T_meas, visible = perceive(self, T_world_cam)
        visible = visible & ~in_blackout
        self.ekf.predict(dt)
        self.ekf.update(T_meas[:, :3, 3], mat_to_quat_batch(T_meas), visible)
        if cfg.lost_pose_source == "ekf":
            T_lost = self.ekf.T_world_obj
        else:
            T_lost = self.T_world_obj_est
        self.T_world_obj_est = np.where(visible[:, None, None], T_meas, T_lost)
        self.lost_time = np.where(visible, 0.0, self.lost_time + dt)
        self.ever_lost |= ~visible
        # grasp target on the estimate
        self._select_grasp(slice(None), T_world_tcp)
        self.P_o_prev = self.P_o
        dist_prev, rot_prev = self.dist, self.rot_err
        self.P_o, self.dist, self.rot_err = grasp_errors(
            self.T_world_obj_est, self.T_obj_target, self.kp_tcp, P_g, T_world_tcp
        )
        # closure test against the true object pose, up to the object's symmetry (a can turned
        # about its axis is the same can: a grasp planned on any such orientation is as good)
        err_true = closure_errors(
            T_world_obj, self.T_world_obj_est, self.T_obj_target, self.kp_tcp, P_g, self._symmetry
        )
        still = np.abs(self.qvel).max(axis=1) < cfg.close_max_joint_speed
        close_ok = close_now & (err_true < cfg.close_distance) & still
        held = close_ok.copy()
        if cfg.physics_check and close_ok.any():
            held[close_ok] = self._physics_confirm(np.where(close_ok)[0])
        if self._worker is not None:
            self._worker.help(self.model, self.data, self._is_pad, self._is_obj)
            self.collision = self._worker.wait()
        failed = close_now & ~held
        self.closed |= close_now
        self.attempts += failed
        self.reopen_timer = np.where(failed, cfg.reopen_delay, self.reopen_timer)
        self.success |= held
        self.time_to_grasp = np.where(held, t, self.time_to_grasp)
        self.visible = visible
        # 7. reward
        x = RewardInputs(
            dist=self.dist, dist_prev=dist_prev, rot_err=self.rot_err, rot_err_prev=rot_prev,
            collision=self.collision, visible=visible, closed=close_now, close_ok=close_ok,
            grasp_success=held, qvel=self.qvel,
        )
        reward, terms = self.reward_table(x)
        for k, v in terms.items():
            self.episode_terms[k] += v
        # termination / truncation
        term = held.copy()
        outcome = np.where(held, OUTCOME_SUCCESS, OUTCOME_RUNNING)
        if cfg.terminate_on_collision:
            c = self.collision & ~term
            outcome = np.where(c, OUTCOME_COLLISION, outcome)
            term |= c
        if cfg.view_loss_reset_after >= 0:
            lost = (self.lost_time > cfg.view_loss_reset_after) & ~term
            outcome = np.where(lost, OUTCOME_TRACKING, outcome)
            term |= lost
        gf = (self.attempts >= cfg.max_grasp_attempts) & ~term
        outcome = np.where(gf, OUTCOME_GRASP_FAIL, outcome)
        term |= gf
        trunc = (self.steps >= cfg.max_steps) & ~term
        outcome = np.where(trunc, OUTCOME_TIMEOUT, outcome)
        self.outcome = outcome
        self._write_obs()
        return StepResult(self._obs, reward.astype(np.float32), term, trunc, terms)

    def close(self) -> None:
        """Stop the collision worker, if any."""
        if self._worker is not None:
            self._worker.close()
            self._worker = None
        if self._blas_limit is not None:
            self._blas_limit.restore_original_limits()
            self._blas_limit = None

    # ------------------------------------------------------------------ physics
    def _physics_confirm(self, idx: np.ndarray) -> np.ndarray:
        from karl.sim.physics import PhysicsGraspCheck

        if self._physics is None:
            self._physics = PhysicsGraspCheck(self.obj, self.cfg.scene)
        out = np.zeros(idx.size, bool)
        for k, i in enumerate(idx):
            out[k] = self._physics.check(
                q=self.q[i], p_world_obj=self.motion.p_world_obj[i], q_world_obj=self.motion.q_world_obj[i],
                v_world=self.motion.v_world[i],
            ).held
        return out

    # ------------------------------------------------------------------ views
    def true_T_world_obj(self) -> np.ndarray:
        """Ground-truth object poses (N, 4, 4)."""
        return make_T(self.motion.p_world_obj, self.motion.q_world_obj)

    def T_world_tcp(self) -> np.ndarray:
        """TCP poses (N, 4, 4)."""
        return self._frames()[1]

    def T_world_cam(self) -> np.ndarray:
        """Wrist camera poses (N, 4, 4), OpenCV convention."""
        return self._frames()[2]
