"""The batched eye-on-hand task: N envs stepped together in the kinematic world, over one object or several.

:class:`BatchedEnv` holds all per-env state as (N, ...) numpy arrays; it has no auto-reset.  Over
several objects each env slot carries its object's tables (grasp pool, keypoints, symmetry, rest
height, registration table) and the per-env MuJoCo work runs once per object on its own model
(:class:`ObjectGroup`), so the whole batch is one step.
:class:`~karl.task.vec_env.KarlVecEnv` (SB3) and :class:`~karl.task.gym_env.KarlEnv` (gymnasium)
are thin views on it.  One control step (``dt = 1 / control_hz``) is the paper's loop
(Algorithm 1), one named stage after another (:meth:`BatchedEnv.step`):

1. **arm**: the policy's joint action in [−1, 1] is scaled to the motion-limit profile's joint
   speed and limited (joint speed, TCP speed, joint acceleration; the whole vector is scaled so its
   direction is kept, :func:`karl.sim.limits.limit_joint_velocity`), then integrated.  During the
   scripted settle / lift / hold after a closure the lift command replaces the policy's, and with
   ``lost_control = "look_at"`` the look-at servo replaces it while the pose is lost (gripper open).
2. **gripper**: a gripper action above ``close_threshold`` starts a closure (the premature-grasp
   guard may refuse it; none starts while the look-at servo has the arm); the grasp is an event of several steps (:mod:`karl.task.grasp_event`).
3. **object**: the scripted motion advances (paused while the object is being lifted).
4. **kinematics**: flange, TCP, camera and gripper keypoints from the UR5e DH chain.
5. **collisions**: MuJoCo ``mj_collision`` per env (optionally in a worker process).
6. **perception**: the oracle's mask presence (camera frustum, occlusion, forced blackouts) and
   pose; after a loss the pose comes back only through the tracker's bridge or a re-registration
   (:mod:`karl.task.reacquisition`); the EKF is updated with every fresh pose.
7. **estimate**: the fresh pose, or while there is none the EKF belief (KARL) or the last seen pose
   (EARL); grasp selection on it, keypoints and errors.
8. **grasp event**: closing / settle / lift / hold advance and the judge decides.
9. **reward**: the eight terms (:mod:`karl.task.rewards`).
10. **termination**: collision (outranks a success on the same step), success, tracking failure
    (:mod:`karl.task.outcomes`); running out of time *truncates* (PPO bootstraps on it).

Every episode's random numbers (start, motion, blackout schedule, perception noise, registration
outcomes) come from its own stream keyed by ``(seed, row, episode index)``
(:mod:`karl.sim.keyed_random`), so every method meets the same episodes whatever its control rate.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import mujoco
import numpy as np
from threadpoolctl import threadpool_limits

from karl.errors import KarlError
from karl.geometry import invert, make_T, rotation_angle_between, transform_points
from karl.geometry.jit import make_T_batch, mat_to_quat_batch, njit
from karl.grasping.select import BatchedGraspSelector, GraspSelectionConfig
from karl.objects.spec import ObjectSpec
from karl.perception.oracle import OracleNoise, oracle_observe
from karl.sim import keyed_random as kr
from karl.sim.arm_frames import arm_frames
from karl.sim.collisions import CollisionWorker, collide_batch
from karl.sim.config import SceneConfig, get_motion, get_workspace, load_camera_config, load_robot_config
from karl.sim.limits import JointLimiter
from karl.sim.motion import ObjectMotion
from karl.sim.scene import build_scene
from karl.task.config import EnvConfig
from karl.task.grasp_event import (
    PHASE_CLOSING, PHASE_HOLD, PHASE_LIFT, PHASE_OPEN, PHASE_REOPENING, PHASE_SETTLE, KinematicJudge,
    PhysicsJudge, SlotPhysicsJudges, kinematic_lift_time,
)
from karl.task.kernels import SYMMETRY_CODES, closure_errors, grasp_errors
from karl.task.observation import build_observation, obs_dim
from karl.task.outcomes import (
    OUTCOME_COLLISION, OUTCOME_GRASP_FAIL, OUTCOME_NAMES, OUTCOME_RUNNING, OUTCOME_SUCCESS, OUTCOME_TIMEOUT,
    OUTCOME_TRACKING,
)
from karl.task.reacquisition import Reacquisition
from karl.task.rewards import DEFAULT_WEIGHTS, TERM_NAMES, RewardInputs, RewardTable, RewardWeights

__all__ = ["BatchedEnv", "StepResult", "OUTCOME_NAMES", "OUTCOME_RUNNING", "OUTCOME_SUCCESS", "OUTCOME_TIMEOUT",
           "OUTCOME_COLLISION", "OUTCOME_TRACKING", "OUTCOME_GRASP_FAIL"]

#: Grasp selection in the env: every grasp of an object inside the workspaces is within the
#: UR5e's reach and above the table by construction, so only approaches from below (more than
#: asin(0.3) ≈ 17.5° above horizontal) are ruled out.
ENV_GRASP_SELECTION = GraspSelectionConfig(
    max_approach_up_deg=17.5, min_tcp_height=-1.0, min_palm_height=-1.0, reach_radius=10.0
)

#: Random streams of an episode (:class:`karl.sim.keyed_random.Stream`); one number per purpose.
STREAM_START = kr.Stream.START
STREAM_BLACKOUT = kr.Stream.BLACKOUT
STREAM_REGISTRATION = kr.Stream.REGISTRATION
STREAM_NEAR = kr.Stream.NEAR


def _resolve_object(name: str) -> ObjectSpec:
    """Object with its grasp pool, by registry name or alias (primitives always exist)."""
    from karl.grasping import load_target

    return load_target(name)


@njit
def _clean_actions(a: np.ndarray) -> np.ndarray:
    """Actions clipped to [−1, 1], NaN → 0 (as ``np.clip(np.nan_to_num(a), -1, 1)``), a new array."""
    out = np.empty_like(a)
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            x = a[i, j]
            out[i, j] = 0.0 if x != x else min(max(x, -1.0), 1.0)
    return out


#: External perception for :meth:`BatchedEnv.step`: (env, T_world_cam (N, 4, 4)) → (T_meas, mask).
Perceive = Callable[["BatchedEnv", np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass
class StepResult:
    """Arrays returned by :meth:`BatchedEnv.step` (N envs)."""

    obs: np.ndarray  # (N, obs_dim) float32
    reward: np.ndarray  # (N,) float32
    terminated: np.ndarray  # (N,) bool
    truncated: np.ndarray  # (N,) bool
    terms: dict[str, np.ndarray]  # weighted reward terms (N,)


@dataclass
class ObjectGroup:
    """One object of a batch: its contiguous block of env slots and its kinematic MuJoCo scene.

    The per-env MuJoCo work (collisions, occlusion rays) runs once per group on the group's own
    model, one env after the other on the scratch ``data``.
    """

    index: int  # the object's number in the batch (``BatchedEnv.objects``)
    obj: ObjectSpec
    rows: slice  # the group's env slots
    model: mujoco.MjModel
    info: object  # karl.sim.scene.SceneInfo
    data: mujoco.MjData  # scratch for the MuJoCo pass
    qpos: np.ndarray  # (n_k, nq) scratch kinematic states of the group's envs
    is_hand: np.ndarray  # (ngeom,) bool, :func:`karl.sim.collisions.hand_geoms`
    kp_obj: np.ndarray  # (K_k, 3) object keypoints, object frame, m

    @property
    def is_pad(self) -> np.ndarray:
        return self.info.geom_is_pad

    @property
    def is_obj(self) -> np.ndarray:
        return self.info.geom_is_object


def _same_layout(scenes: list[tuple]) -> bool:
    """Whether the kinematic scenes ``[(model, info)]`` share one qpos layout: the same size, arm and object
    addresses, and home values outside the object's free joint (which every step overwrites)."""
    info0 = scenes[0][1]
    free = np.zeros(len(info0.home_qpos), bool)
    free[info0.object_qpos_adr : info0.object_qpos_adr + 7] = True
    for _, info in scenes[1:]:
        if (info.home_qpos.shape != info0.home_qpos.shape or info.object_qpos_adr != info0.object_qpos_adr
                or not np.array_equal(info.arm_qpos_adr, info0.arm_qpos_adr)
                or not np.array_equal(info.home_qpos[~free], info0.home_qpos[~free])):
            return False
    return True


def slot_counts(num_envs: int, num_objects: int) -> np.ndarray:
    """(K,) env slots per object: ``num_envs`` split as evenly as possible, the first objects take the
    remainder (the blocks are contiguous, object 0 first)."""
    counts = np.full(num_objects, num_envs // num_objects)
    counts[: num_envs % num_objects] += 1
    return counts


class BatchedEnv:
    """N kinematic-world eye-on-hand envs stepped together, over one object or several.

    Over several objects (``objects``) every env slot carries its object's tables (grasp pool,
    keypoints, symmetry, rest height, MuJoCo scene, contact model, registration table): the slots are
    split as evenly as possible into contiguous blocks, object 0 first (:func:`slot_counts`), and
    object ``k`` keys its episodes with row ``1000 · row + k`` and its own episode counter, so a batch
    over a set of objects runs exactly the episodes of one single-object env per object
    (:class:`karl.task.multi.MultiObjectEnv`), in one step.

    Args:
        num_envs: number of envs (≥ 1).
        cfg: environment settings.
        reward_weights: weights of the eight reward terms.
        seed: the run's seed; with ``row`` it keys every episode's random stream.
        obj: the target object (default: resolved from ``cfg.object``).
        row: experiment row (or any integer) that separates the episode streams of one seed.
        objects: several target objects instead of ``obj`` (at most ``num_envs``: extra ones are dropped).
    """

    def __init__(
        self,
        num_envs: int,
        cfg: EnvConfig | None = None,
        reward_weights: RewardWeights | None = None,
        seed: int | None = 0,
        obj: ObjectSpec | None = None,
        row: int = 0,
        *,
        objects: Sequence[ObjectSpec] | None = None,
    ) -> None:
        if not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise KarlError(f"number of envs must be a positive integer (got {num_envs!r})")
        from karl.task.config import load_env_config

        self.cfg = cfg or load_env_config()
        self.n = n = int(num_envs)
        self.robot_cfg = load_robot_config()
        self.cam_cfg = load_camera_config()
        self.profile = self.robot_cfg.limits(self.cfg.limit_profile)
        self._init_objects(obj, objects)
        self.workspace = get_workspace(self.cfg.workspace)
        self.reward_table = RewardTable(reward_weights or DEFAULT_WEIGHTS)
        self._configure_motions()
        self.obs_dim = obs_dim(self.cfg.obs_layout)

        self._init_groups()
        self._init_frames()
        self._init_slot_tables()
        self._init_collision_tables()
        self._limiter = JointLimiter(self.profile, self.T_tool0_tcp[:3, 3])

        arm = self.robot_cfg.arm
        self.q_lower = np.asarray(arm.lower)
        self.q_upper = np.asarray(arm.upper)
        self.qvel_limit = np.asarray(arm.velocity_limit)
        #: rad/s per unit of joint action: the profile's joint speed.
        self.cmd_scale = np.asarray(self.profile.joint_speed, float)
        self._look_at_gains = self.cfg.look_at_gains()
        #: (N,) bool: envs the look-at servo moved in the last step (``lost_control = "look_at"``).
        self.looking = np.zeros(n, bool)
        self.home = np.asarray(arm.home)
        self.base_pos = np.asarray(arm.base_pos)
        g = self.robot_cfg.gripper
        self.closing_time = g.stroke / g.speed  # s, the 2F-85 from open to closed
        self.lift_time = kinematic_lift_time(self.cfg.settle_time, self.cfg.lift_height, self.profile.tcp_speed,
                                             self.cfg.hold_time)

        # ---- per-env state
        self.q = np.tile(self.home, (n, 1))
        self.qvel = np.zeros((n, 6))
        self.phase = np.zeros(n, np.int8)
        self.phase_t = np.zeros(n)  # s in the current phase
        self.closed = np.zeros(n, bool)  # gripper commanded closed (observation's b)
        self.attempts = np.zeros(n, int)  # failed grasps
        self.closures = np.zeros(n, int)  # closures started
        self.premature = np.zeros(n, int)  # closures refused by the guard or started on a stale estimate
        self.steps = np.zeros(n, int)
        self.lost_time = np.zeros(n)  # s since the last fresh perception pose
        #: s without a fresh pose counted while the gripper is open or reopening (searching, approaching):
        #: the tracking-failure clock.  A grasp event in progress (closing, settle, lift, hold) pauses it:
        #: the object is then in the hand, told by the fingers, not the camera (the fingers and the
        #: object's nearness often hide it from the wrist camera then).
        self.lost_search_time = np.zeros(n)
        self.blackout = np.zeros((n, 2))  # start, end (s); inf while an approach-triggered one is pending
        self._blackout_pending = np.zeros(n, bool)  # blackout_trigger = "approach": not begun yet
        self._blackout_dur = np.zeros(n)  # s, its length
        self._blackout_dist = np.zeros(n)  # m, its trigger distance
        self.motion = ObjectMotion(n, self.workspace, self._rest_heights())
        self.motion_id = np.zeros(n, int)
        self.grasp_idx = np.full(n, -1)
        self.T_obj_target = np.tile(np.eye(4), (n, 1, 1))
        self.T_world_obj_est = np.tile(np.eye(4), (n, 1, 1))
        self.T_world_obj_true = np.tile(np.eye(4), (n, 1, 1))
        self.P_o = np.zeros((n, 4, 3))
        self.P_o_prev = np.zeros((n, 4, 3))
        self.dist = np.zeros(n)
        self.rot_err = np.zeros(n)
        self.visible = np.ones(n, bool)  # mask present this step
        self.has_pose = np.ones(n, bool)  # a fresh perception pose this step
        self.collision = np.zeros(n, bool)
        #: What the collision that ended the episode touched (index into ``COLLISION_KINDS``; 0 = none).
        self.collision_kind = np.zeros(n, np.int8)
        #: The grasp phase (index into ``PHASE_NAMES``) at that collision; −1 = none.
        self.collision_phase = np.full(n, -1, np.int8)
        self.outcome = np.zeros(n, int)
        self.success = np.zeros(n, bool)
        self.time_to_grasp = np.full(n, np.nan)
        self.ever_lost = np.zeros(n, bool)
        self.peak_tcp_speed = np.zeros(n)  # m/s, max over the episode
        self.p_tcp_prev = np.zeros((n, 3))
        self.episode_index = np.full(n, -1, np.int64)
        self.keys = np.zeros(n, np.uint64)
        self._obs = np.zeros((n, self.obs_dim), np.float32)
        self._P_g_cache = np.zeros((n, 4, 3))
        self._lift_z_goal = np.zeros(n)
        #: Weighted reward terms summed over the running episode, (8, N) in ``TERM_NAMES`` order.
        self.episode_term_sums = np.zeros((len(TERM_NAMES), n))
        self.episode_terms = dict(zip(TERM_NAMES, self.episode_term_sums))
        from karl.estimation.batched import BatchedPoseEKF

        self.ekf = BatchedPoseEKF(n)
        self.seed(seed, row)
        self.oracle_noise = OracleNoise(n, np.random.default_rng(0))
        oc = self.oracle_noise.cfg
        self._oracle_cfg = oc if self.cfg.oracle_noise else dataclasses.replace(oc, pos_bias_cam=(0.0, 0.0, 0.0))
        self.kin_judge = KinematicJudge(n, self.cfg.close_distance, self.cfg.close_max_rel_speed)
        #: With the physics judge: one ``(object, episode, kinematic verdict, physics verdict, reason)``
        #: per finished closure, so the two judges can be compared on the same closures.
        self.closure_log: list[tuple[str, int, bool, bool, str]] = []
        #: With the physics judge, beside each ``closure_log`` entry: how that closure began
        #: (:meth:`_closure_detail`), so a failure can be traced to where and how the gripper closed.
        self.closure_details: list[dict[str, float | int | bool]] = []
        self._kin_verdict = np.zeros(n, bool)
        #: (N, 5) the state at each env's last closure start: its step, the mean gripper-keypoint distance to
        #: the selected grasp on the estimate and the largest on the true object (m), the rotation error on
        #: the estimate (rad) and the TCP's speed relative to the object (m/s, world frame); (N,) the grasp
        #: selected then and whether the pose was fresh.
        self._close_start = np.zeros((n, 5))
        self._close_grasp = np.zeros(n, np.int64)
        self._close_fresh = np.zeros(n, bool)
        #: Physics judge only: envs whose closing fingers hold the object in physics this step (the session
        #: released it to contact forces), and its physics pose (world frame).
        self._phys_released = np.zeros(n, bool)
        self._T_world_obj_phys = np.tile(np.eye(4), (n, 1, 1))
        self.phys_judge: PhysicsJudge | SlotPhysicsJudges | None = None
        if self.cfg.judge == "physics":
            self.phys_judge = self._physics_judge()
            self.closing_time = self.phys_judge.closing_time
        self.reacq = Reacquisition(n, mode=self.cfg.reacquire, bridge_s=self.cfg.tracker_bridge_s,
                                   max_seeded=self.cfg.max_seeded_attempts,
                                   sampler=self._registration_sampler())
        # The step's small batched products are fastest on one BLAS thread, and the second core
        # belongs to the collision worker: an idle OpenBLAS thread spinning on it would slow both.
        self._blas_limit = threadpool_limits(1, user_api="blas")
        self.reset(np.arange(n))

    # ------------------------------------------------------------------ set-up
    def _init_objects(self, obj: ObjectSpec | None, objects: Sequence[ObjectSpec] | None) -> None:
        """The batch's objects, each slot's object (:attr:`object_id`), the slot blocks (:attr:`bounds`)."""
        if objects is not None and obj is not None:
            raise KarlError("pass either obj or objects, not both")
        #: True for a batch over a set of objects: object k keys its episodes with row 1000 · row + k.
        self.object_set = objects is not None
        objs = list(objects)[: self.n] if objects is not None else [obj or _resolve_object(self.cfg.object)]
        if not objs:
            raise KarlError("objects: need at least one object")
        for o in objs:
            if len(o.T_obj_grasp) == 0:
                raise KarlError(f"object {o.name!r} has no grasp pool: generate one with `karl grasps`")
        self.objects: list[ObjectSpec] = objs
        self.names = [o.name for o in objs]
        counts = slot_counts(self.n, len(objs))
        #: (K + 1,) slot blocks: object k owns slots ``bounds[k] : bounds[k + 1]``.
        self.bounds = np.concatenate([[0], np.cumsum(counts)])
        #: (N,) each env slot's object (index into :attr:`objects`).
        self.object_id = np.repeat(np.arange(len(objs)), counts)

    def _rest_heights(self) -> float | np.ndarray:
        """Rest height (m) of the object: one number, or (N,) per slot for several objects."""
        if len(self.objects) == 1:
            return self.objects[0].rest_height
        return np.array([o.rest_height for o in self.objects], float)[self.object_id]

    def _configure_motions(self) -> None:
        """Motion patterns and their probabilities from ``cfg.motions``, or the trajectory file
        ``cfg.trajectory`` for every episode."""
        if self.cfg.trajectory:
            from karl.sim.trajectory_file import check_clearance, load_trajectory, trajectory_motion

            for o in self.objects:
                check_clearance(load_trajectory(self.cfg.trajectory), o.rest_height, o.name)
            self._motion_cdf = np.ones(1)
            self._motions = [trajectory_motion(self.cfg.trajectory)]
            return
        names = list(self.cfg.motions)
        probs = np.array([self.cfg.motions[m] for m in names], float)
        self._motion_cdf = np.cumsum(probs / probs.sum())
        self._motions = [get_motion(m) for m in names]

    def _init_groups(self) -> None:
        """One :class:`ObjectGroup` per object: its kinematic scene and scratch MuJoCo data."""
        from karl.sim.collisions import hand_geoms

        scenes = [build_scene(o, SceneConfig(object=o.name, scene=self.cfg.scene, visual=False),
                              mode="kinematic") for o in self.objects]
        #: (N, nq) scratch states of all slots when every scene lays out qpos alike (written in one go;
        #: the groups' ``qpos`` are row blocks of it), else None (written group by group).
        self._qpos_all = np.tile(scenes[0][1].home_qpos, (self.n, 1)) if _same_layout(scenes) else None
        self._groups: list[ObjectGroup] = []
        for k, (o, (model, info)) in enumerate(zip(self.objects, scenes)):
            rows = slice(int(self.bounds[k]), int(self.bounds[k + 1]))
            qpos = (self._qpos_all[rows] if self._qpos_all is not None
                    else np.tile(info.home_qpos, (rows.stop - rows.start, 1)))
            self._groups.append(ObjectGroup(k, o, rows, model, info, mujoco.MjData(model), qpos,
                                            hand_geoms(model), np.asarray(o.keypoints_obj, float)))

    def _init_frames(self) -> None:
        """Fixed offsets from the flange (``tool0``) read off the model at home (the robot's: the same in
        every object's scene)."""
        frames = [self._robot_frames(g) for g in self._groups]
        for f in frames[1:]:
            if not all(np.array_equal(a, b) for a, b in zip(frames[0], f)):
                raise KarlError("the objects' scenes place the robot differently; one batch needs one robot")
        self.T_tool0_tcp, self.T_tool0_cam, self.kp_tool0 = frames[0]
        self.kp_tcp = transform_points(invert(self.T_tool0_tcp), self.kp_tool0)  # (4, 3)

    @staticmethod
    def _robot_frames(g: ObjectGroup) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(T_tool0_tcp, T_tool0_cam (OpenCV axes), gripper keypoints (4, 3) in tool0)`` of a scene."""
        m, d, info = g.model, mujoco.MjData(g.model), g.info
        d.qpos[:] = info.home_qpos
        mujoco.mj_forward(m, d)  # (mj_kinematics alone does not place cameras)
        sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tool0")
        T_world_tool0 = make_T(d.site_xpos[sid], d.site_xmat[sid].reshape(3, 3))
        T_tool0_world = invert(T_world_tool0)
        T_world_tcp = make_T(d.site_xpos[info.tcp_site], d.site_xmat[info.tcp_site].reshape(3, 3))
        cam = info.camera
        T_world_camgl = make_T(d.cam_xpos[cam], d.cam_xmat[cam].reshape(3, 3))
        # OpenCV camera convention (x right, y down, z forward) from MuJoCo's (x right, y up, −z forward).
        T_tool0_cam = T_tool0_world @ T_world_camgl @ np.diag([1.0, -1.0, -1.0, 1.0])
        kp_world = d.site_xpos[info.keypoint_sites]
        return T_tool0_world @ T_world_tcp, T_tool0_cam, transform_points(T_tool0_world, kp_world)

    def _init_slot_tables(self) -> None:
        """Per-slot object tables: grasp pools (one selector over all), keypoints (N, K, 3) padded to the
        largest set with a count, symmetry codes."""
        objs, oid = self.objects, self.object_id
        self._selector = BatchedGraspSelector.per_slot([np.asarray(o.T_obj_grasp, float) for o in objs], oid,
                                                       ENV_GRASP_SELECTION)
        self._first_grasp = np.stack([np.asarray(o.T_obj_grasp[0], float) for o in objs])  # (K, 4, 4)
        k_max = max(len(g.kp_obj) for g in self._groups)
        kp = np.zeros((len(objs), k_max, 3))
        for g in self._groups:
            kp[g.index, : len(g.kp_obj)] = g.kp_obj
        #: (N, K, 3) each slot's object keypoints (object frame, m; rows past its count are padding)
        #: and (N,) their counts.
        self._kp_slot = kp[oid]
        self._kp_count = np.array([len(g.kp_obj) for g in self._groups], np.int64)[oid]
        self._symmetry = np.array([SYMMETRY_CODES[o.symmetric] for o in objs], np.int64)[oid]

    def _init_collision_tables(self) -> None:
        self._has_obstacles = self._groups[0].info.obstacle_geoms.size > 0
        # A collision worker process overlaps MuJoCo with the numpy work (not with obstacles:
        # their occlusion rays are cast inside this process's MuJoCo pass).
        self._worker: CollisionWorker | None = None
        #: This process's share of the worker's pass: every group's scene, in block order.
        self._worker_scenes = [(g.model, g.data, g.is_pad, g.is_obj) for g in self._groups]
        if self.cfg.collision_worker and not self._has_obstacles:
            nq = max(g.model.nq for g in self._groups)
            self._worker = CollisionWorker(self.objects, self.cfg.scene, self.n, nq, bounds=self.bounds)

    def _physics_judge(self) -> PhysicsJudge | SlotPhysicsJudges:
        """The physics judge: the object's, or one per object made when its first slot closes."""
        cfg = self.cfg
        if len(self.objects) == 1:
            return PhysicsJudge(self.objects[0], cfg.scene, world=cfg.judge_world)
        return SlotPhysicsJudges(self.objects, self.object_id, cfg.scene, cfg.judge_world)

    def _registration_sampler(self):
        """The re-registration outcome sampler (:data:`karl.task.reacquisition.RegistrationSampler`):
        the registration model's table of each slot's object; None without re-registration."""
        if self.cfg.reacquire != "reregister":
            return None
        from karl.perception.registration_model import load_registration_model

        reg = load_registration_model()
        table = reg.object_index(self.names)[self.object_id]  # (N,) int32

        def sample(rows, seeded, pe, re, u):
            c = np.ascontiguousarray
            return reg.sample(table[rows], c(seeded, np.bool_), c(pe, np.float64), c(re, np.float64),
                              c(u, np.float64))

        return sample

    # ------------------------------------------------------------------ one-object views
    def _single(self, what: str) -> ObjectGroup:
        if len(self._groups) != 1:
            raise KarlError(f"this batch holds {len(self._groups)} objects: it has no single {what} "
                            f"(per slot: objects[object_id[i]]; per object: groups)")
        return self._groups[0]

    @property
    def groups(self) -> list[ObjectGroup]:
        """The objects' slot blocks and scenes (:class:`ObjectGroup`), object 0 first."""
        return self._groups

    @property
    def symmetry(self) -> np.ndarray:
        """(N,) each slot's object symmetry code (:data:`karl.task.kernels.SYMMETRY_CODES`: 0 none,
        1 about the object's z axis, 2 any orientation); read-only."""
        out = self._symmetry.view()
        out.flags.writeable = False
        return out

    @property
    def obj(self) -> ObjectSpec:
        """The target object of a one-object batch (a batch over several has none: an error)."""
        return self._single("obj").obj

    @property
    def model(self) -> mujoco.MjModel:
        return self._single("model").model

    @property
    def info(self):
        return self._single("info").info

    @property
    def data(self) -> mujoco.MjData:
        return self._single("data").data

    @property
    def kp_obj(self) -> np.ndarray:
        """(K, 3) the object's keypoints (object frame, m)."""
        return self._single("kp_obj").kp_obj

    @property
    def T_obj_grasp(self) -> np.ndarray:
        """(G, 4, 4) the object's grasp pool (TCP poses, object frame)."""
        self._single("T_obj_grasp")
        return self._selector.T_obj_grasp

    @property
    def _qpos(self) -> np.ndarray:
        return self._single("_qpos").qpos

    @property
    def _is_pad(self) -> np.ndarray:
        return self._single("_is_pad").is_pad

    @property
    def _is_obj(self) -> np.ndarray:
        return self._single("_is_obj").is_obj

    @property
    def _is_hand(self) -> np.ndarray:
        return self._single("_is_hand").is_hand

    def seed(self, seed: int | None, row: int | None = None) -> None:
        """Key the episode streams with ``(seed, row)`` and restart the episode counter at 0.

        The next episodes started by :meth:`reset` are episodes 0, 1, 2 … of that key, in the order
        the envs are reset; episode ``k`` is the same whichever env slot or method runs it.  Over a set
        of objects object ``k`` has row ``1000 · row + k`` and its own counter.
        """
        self._seed = int(np.random.SeedSequence().entropy % (2**31)) if seed is None else int(seed)
        if self._seed < 0:
            raise KarlError(f"seed must be ≥ 0 (got {self._seed})")
        self._row = getattr(self, "_row", 0) if row is None else int(row)
        k = np.arange(len(self.objects), dtype=np.int64)
        rows = 1000 * self._row + k if self.object_set else np.full(k.size, self._row, np.int64)
        #: (N,) the episode-key row of each slot (its object's).
        self.slot_row = rows[self.object_id]
        #: (K,) episodes started per object since :meth:`seed`.
        self.episode_counter = np.zeros(len(self.objects), np.int64)

    @property
    def _next_episode(self) -> int:
        """Episodes started since :meth:`seed` (all objects together)."""
        return int(self.episode_counter.sum())

    def _number_episodes(self, idx: np.ndarray) -> np.ndarray:
        """The next episode numbers (k,) for the slots ``idx``: each object's counter counts on in the
        order of ``idx`` (the counters advance)."""
        if len(self.objects) == 1:
            ep = self.episode_counter[0] + np.arange(idx.size, dtype=np.int64)
            self.episode_counter[0] += idx.size
            return ep
        k_of = self.object_id[idx]
        order = np.argsort(k_of, kind="stable")
        per = np.bincount(k_of, minlength=len(self.objects))
        first = np.cumsum(per) - per  # position in ``order`` of each object's first slot
        rank = np.empty(idx.size, np.int64)
        rank[order] = np.arange(idx.size) - first[k_of[order]]
        ep = self.episode_counter[k_of] + rank
        self.episode_counter += per
        return ep

    # ------------------------------------------------------------------ reset
    def reset(self, idx: np.ndarray, episodes: np.ndarray | None = None) -> np.ndarray:
        """Start the next episodes in envs ``idx`` (others untouched); returns the full observation.

        ``episodes`` (one number per env in ``idx``) starts those episodes of the ``(seed, row)`` key
        instead, without advancing the counter: e.g. to re-simulate a failed evaluation episode alone.
        """
        idx = np.asarray(idx, dtype=int).reshape(-1)
        k = idx.size
        if k == 0:
            return self._obs
        if self.phys_judge is not None:
            self.phys_judge.end_all(idx)
        if episodes is None:
            ep = self._number_episodes(idx)
        else:
            ep = np.asarray(episodes, dtype=np.int64).reshape(-1)
            if ep.size != k or (ep < 0).any():
                raise KarlError(f"reset: need one episode number ≥ 0 per env (got {ep.tolist()} for {k} envs)")
        self.episode_index[idx] = ep
        keys = kr.episode_keys(self._seed, self.slot_row[idx], ep)
        self.keys[idx] = keys
        cfg = self.cfg
        u = kr.uniform(keys, 0, STREAM_START, 8)  # (k, 8): 6 joints (drawn by _start_q), motion pick, spare
        self.q[idx] = self._start_q(keys, 0)
        self.qvel[idx] = 0.0
        self.phase[idx] = PHASE_OPEN
        self.phase_t[idx] = 0.0
        self.closed[idx] = False
        self.attempts[idx] = 0
        self.closures[idx] = 0
        self.premature[idx] = 0
        self.steps[idx] = 0
        self.lost_time[idx] = 0.0
        self.lost_search_time[idx] = 0.0
        self.outcome[idx] = OUTCOME_RUNNING
        self.collision_kind[idx] = 0
        self.collision_phase[idx] = -1
        self.success[idx] = False
        self.time_to_grasp[idx] = np.nan
        self.ever_lost[idx] = False
        self.peak_tcp_speed[idx] = 0.0
        self.episode_term_sums[:, idx] = 0.0
        mid = np.minimum(np.searchsorted(self._motion_cdf, u[:, 6], side="right"), len(self._motions) - 1)
        self.motion_id[idx] = mid
        self._reset_motion(idx, mid, keys)
        if cfg.object_start == "near":
            self._place_near(idx, keys)
        b = kr.uniform(keys, 0, STREAM_BLACKOUT, 3)
        has_bo = b[:, 0] < cfg.blackout_prob
        start = cfg.blackout_start[0] + b[:, 1] * (cfg.blackout_start[1] - cfg.blackout_start[0])
        dur = cfg.blackout_time[0] + b[:, 2] * (cfg.blackout_time[1] - cfg.blackout_time[0])
        if cfg.blackout_trigger == "approach":  # begins in the approach (_trigger_blackouts)
            lo, hi = cfg.blackout_approach
            self._blackout_pending[idx] = has_bo
            self._blackout_dur[idx] = dur
            self._blackout_dist[idx] = lo + b[:, 1] * (hi - lo)
            self.blackout[idx] = np.inf
        else:
            self.blackout[idx, 0] = np.where(has_bo, start, np.inf)
            self.blackout[idx, 1] = np.where(has_bo, start + dur, np.inf)
        # a start clear of collisions, kinematics + initial registration (oracle; Algorithm 1 starts with
        # the object registered)
        T_world_obj = make_T_batch(self.motion.p_world_obj[idx], self.motion.q_world_obj[idx])
        self.T_world_obj_true[idx] = T_world_obj
        self._clear_start(idx, keys)
        frames = self._frames(idx)
        self.p_tcp_prev[idx] = frames[1][:, :3, 3]
        self.oracle_noise.reset_keyed(idx, keys)
        T_meas, _ = self._observe(idx, T_world_obj, frames[2], None)
        self.reacq.reset(idx)
        self._register(idx, T_meas, frames)
        self.visible[idx] = True
        self.has_pose[idx] = True
        return self._obs

    #: Redraws of an arm start that touches the object or the scene (:meth:`_clear_start`), then home.
    START_REDRAWS = 8

    def _start_q(self, keys: np.ndarray, attempt: int) -> np.ndarray:
        """Arm start joints (k, 6), rad, of episodes ``keys``: home plus the start mode's noise, draw
        ``attempt`` of the episode's start stream (0 = the episode's own start)."""
        q = np.tile(self.home, (len(keys), 1))
        if self.cfg.start == "center":
            q += 0.03 * kr.normal(keys, attempt, kr.Stream.START_NORMAL, 6)
        elif self.cfg.start == "random":
            q += self.cfg.start_noise * (2.0 * kr.uniform(keys, attempt, STREAM_START, 6) - 1.0)
        return q

    def _clear_start(self, idx: np.ndarray, keys: np.ndarray) -> None:
        """An episode must not start in collision: envs ``idx`` whose start arm touches the object (or the
        table, an obstacle, itself) redraw the arm's start from the episode's stream (attempt 1, 2, …, at most
        :data:`START_REDRAWS`), then fall back to the home pose.  The object's start and motion stay the
        episode's, so every method still meets the same episode.  (The 280 mm cereal box standing on a
        workspace face met the randomly started arm in 3 of 84 episodes of a speed-table cell.)"""
        bad = self._collides(idx)
        for attempt in range(1, self.START_REDRAWS + 2):
            if not bad.any():
                return
            e = idx[bad]
            self.q[e] = (self._start_q(keys[bad], attempt) if attempt <= self.START_REDRAWS
                         else np.tile(self.home, (e.size, 1)))
            bad[bad] = self._collides(e)

    def _collides(self, idx: np.ndarray) -> np.ndarray:
        """(k,) bool: envs ``idx`` in a disallowed contact in their current kinematic state (in-process)."""
        out = np.zeros(idx.size, bool)
        k_of = self.object_id[idx]
        for k in np.unique(k_of).tolist():
            g = self._groups[k]
            rows = idx[k_of == k]
            qpos = np.empty((rows.size, g.model.nq))
            self._fill_states(qpos, g.info, rows)
            col = np.zeros(rows.size, bool)
            collide_batch(g.model, g.data, qpos, g.is_pad, g.is_obj, col)
            out[k_of == k] = col
        return out

    def _reset_motion(self, idx: np.ndarray, mid: np.ndarray, keys: np.ndarray) -> None:
        """Start each env's scripted motion from its own episode stream."""
        self.motion.reset_keyed(idx, self._motions, mid, keys)

    def set_estimate(self, idx: np.ndarray, T_world_obj: np.ndarray) -> None:
        """Initial registration of envs ``idx``: EKF, pose estimate, target grasp, keypoints."""
        idx = np.asarray(idx, dtype=int).reshape(-1)
        self._register(idx, T_world_obj, self._frames(idx))

    def _register(self, idx: np.ndarray, T_world_obj: np.ndarray, frames: tuple) -> None:
        _, T_world_tcp, _, P_g = frames
        self.ekf.reset(idx, T_world_obj)
        self.ekf.set_bounds(idx, self.motion.lower_env[idx], self.motion.upper_env[idx])  # the coasting mean's box
        self.T_world_obj_est[idx] = T_world_obj
        self.grasp_idx[idx] = -1
        self.T_obj_target[idx] = self._first_grasp[self.object_id[idx]]  # until a reachable grasp exists
        self._select_grasp(idx, T_world_tcp)
        P_o, self.dist[idx], self.rot_err[idx] = grasp_errors(
            self.T_world_obj_est[idx], self.T_obj_target[idx], self.kp_tcp, P_g, T_world_tcp
        )
        self.P_o[idx] = P_o
        self.P_o_prev[idx] = P_o
        self._P_g_cache[idx] = P_g
        self._write_obs(idx)

    def _place_near(self, idx: np.ndarray, keys: np.ndarray) -> None:
        """Stage-0 start: object close below the camera's view, still inside the workspace (the
        straight-line patterns only: the other motion families start on their own path)."""
        keep = self.motion.family[idx] == 0
        idx, keys = idx[keep], keys[keep]
        if idx.size == 0:
            return
        p = self._frames(idx)[1][:, :3, 3].copy()
        r = self.cfg.near_radius
        u = kr.uniform(keys, 0, STREAM_NEAR, 3)
        p[:, :2] += r * (2.0 * u[:, :2] - 1.0)
        lo, hi = self.motion.lower_env[idx], self.motion.upper_env[idx]  # (k, 3) each slot's motion box
        p = np.clip(p, lo, hi)
        planar = self.motion.planar[idx]
        z = lo[:, 2] + u[:, 2] * (np.minimum(hi[:, 2], lo[:, 2] + 0.15) - lo[:, 2])
        p[:, 2] = np.where(planar, lo[:, 2], z)
        self.motion.p_world_obj[idx] = p

    # ------------------------------------------------------------------ helpers
    def _frames(self, idx: np.ndarray | slice = slice(None), q: np.ndarray | None = None):
        """``(T_world_tool0, T_world_tcp, T_world_cam, P_g)`` of envs ``idx`` (:func:`arm_frames`)."""
        q = self.q[idx] if q is None else q
        return arm_frames(q, self.base_pos, self.T_tool0_tcp, self.T_tool0_cam, self.kp_tool0)

    def _select_grasp(self, idx: np.ndarray | slice, T_world_tcp: np.ndarray) -> None:
        """``SelectBestGrasp`` on the estimated object pose: nearest reachable pool grasp,
        flip-symmetric, with hysteresis.  Envs where no grasp is reachable keep their target."""
        gi, T_target = self._selector(self.T_world_obj_est[idx], T_world_tcp, self.grasp_idx[idx], idx)
        ok = gi >= 0
        self.T_obj_target[idx] = np.where(ok[:, None, None], T_target, self.T_obj_target[idx])
        self.grasp_idx[idx] = np.where(ok, gi, self.grasp_idx[idx])

    def _observe(
        self, idx: np.ndarray | slice, T_world_obj: np.ndarray, T_world_cam: np.ndarray, occluded: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Oracle perception: the true pose with the calibrated, temporally correlated camera-frame
        noise, and the mask-present flag (each slot's object keypoints)."""
        noise = self.oracle_noise.e[idx] if self.cfg.oracle_noise else np.zeros((len(T_world_obj), 6))
        return oracle_observe(
            T_world_obj, T_world_cam, None, keypoints_obj=self._kp_slot[idx], occluded=occluded, noise=noise,
            cfg=self._oracle_cfg, camera_cfg=self.cam_cfg, keypoint_count=self._kp_count[idx],
        )

    def _write_states(self, qpos: np.ndarray, g: ObjectGroup | None = None) -> None:
        """Kinematic states (arm joints, object pose; fingers open) of group ``g``'s envs into ``qpos``
        (n_k, nq) (``g`` may be left out in a one-object batch).

        Fingers stay at the open position for contact tests: in the kinematic world a closure is
        decided by the grasp judge, and closed kinematic fingers would overlap the object."""
        g = g or self._single("_write_states group")
        self._fill_states(qpos, g.info, g.rows)

    def _fill_states(self, qpos: np.ndarray, info, rows: slice | np.ndarray) -> None:
        """States of slots ``rows`` into ``qpos`` (one row each) in the qpos layout of scene ``info``."""
        qpos[:] = info.home_qpos
        qpos[:, info.arm_qpos_adr] = self.q[rows]
        oa = info.object_qpos_adr
        T = self.T_world_obj_true[rows]
        qpos[:, oa : oa + 3] = T[:, :3, 3]
        qpos[:, oa + 3 : oa + 7] = mat_to_quat_batch(T)

    def _write_all_states(self) -> None:
        """Every group's scratch states (``ObjectGroup.qpos``) for this step's MuJoCo pass."""
        if self._qpos_all is not None:
            self._fill_states(self._qpos_all, self._groups[0].info, slice(None))
            return
        for g in self._groups:
            self._write_states(g.qpos, g)

    def _write_worker_states(self) -> None:
        """Every slot's kinematic state into the collision worker's shared rows (group ``k`` in its first
        ``nq_k`` columns)."""
        qpos = self._worker.qpos
        if self._qpos_all is not None:  # one layout (so one nq): every slot in one go
            self._fill_states(qpos, self._groups[0].info, slice(None))
            return
        for g in self._groups:
            self._fill_states(qpos[g.rows, : g.model.nq], g.info, g.rows)

    def _classify_collisions(self, idx: np.ndarray) -> None:
        """``collision_kind`` of envs ``idx`` (:data:`karl.sim.collisions.COLLISION_KINDS`): what they hit."""
        from karl.sim.collisions import classify_collision

        k_of = self.object_id[idx]
        for k in np.unique(k_of).tolist():
            g = self._groups[k]
            qpos = np.tile(g.info.home_qpos, (g.rows.stop - g.rows.start, 1))
            self._write_states(qpos, g)
            for i in idx[k_of == k].tolist():
                self.collision_kind[i] = classify_collision(g.model, g.data, qpos[i - g.rows.start], g.is_pad,
                                                            g.is_obj, g.info.geom_is_robot, g.is_hand)

    def _recheck_released(self, idx: np.ndarray) -> None:
        """Collisions of envs ``idx``, whose object physics holds between the closing fingers, tested again
        with the object where physics has it instead of on its scripted path (which it left when the pads
        took it): a palm resting on an object the fingers hold is part of the grasp, not a collision;
        the physics judge decides whether that grasp holds."""
        from karl.sim.collisions import classify_collision

        for i in idx.tolist():
            g = self._groups[int(self.object_id[i])]
            qpos = np.empty((1, g.info.home_qpos.shape[0]))
            self._fill_states(qpos, g.info, slice(i, i + 1))
            oa = g.info.object_qpos_adr
            T = self._T_world_obj_phys[i : i + 1]
            qpos[0, oa : oa + 3] = T[0, :3, 3]
            qpos[0, oa + 3 : oa + 7] = mat_to_quat_batch(T)[0]
            if classify_collision(g.model, g.data, qpos[0], g.is_pad, g.is_obj, g.info.geom_is_robot, g.is_hand) == 0:
                self.collision[i] = False

    def _mujoco_pass(self, occluded: np.ndarray | None = None) -> np.ndarray:
        """Collisions (N,) of this step, in-process, one call per object group (:func:`collide_batch`).

        With ``occluded`` (N, K) bool (K ≥ every object's keypoint count) the occlusion rays of each
        slot's object keypoints are cast on the way and fill its first ``K_k`` columns."""
        out = np.zeros(self.n, bool)
        self._write_all_states()
        for g in self._groups:
            occlusion = None
            if occluded is not None:
                kp_world = transform_points(self.T_world_obj_true[g.rows], g.kp_obj)
                occlusion = (g.info.camera, kp_world, g.info.object_body, occluded[g.rows, : len(g.kp_obj)])
            collide_batch(g.model, g.data, g.qpos, g.is_pad, g.is_obj, out[g.rows], occlusion=occlusion)
        return out

    def _write_obs(self, idx: np.ndarray | None = None) -> None:
        """Observation rows ``idx`` (all when None) from the current state."""
        build_observation(
            self._P_g_cache, self.P_o, self.P_o_prev, self.q, self.qvel, self.closed, self.q_lower, self.q_upper,
            self.qvel_limit, out=self._obs, rows=idx, layout=self.cfg.obs_layout,
            pos_sigma3=self.ekf.pos_sigma3 if self.cfg.obs_layout >= 2 else None, lost_time=self.lost_time,
        )

    # ------------------------------------------------------------------ step
    def step(self, action: np.ndarray, perceive: Perceive | None = None) -> StepResult:
        """Advance all envs by one control step.  ``action`` (N, 7) in [−1, 1].

        ``perceive`` replaces the oracle: called after the motion, kinematics and contacts of
        this step, it returns ``(T_world_obj_meas (N, 4, 4), mask (N,) bool)`` — e.g. the
        rendered perception pipeline of ``karl run`` (which then also decides re-registration).
        """
        a = np.asarray(action)
        if a.shape != (self.n, 7):
            raise KarlError(f"action must have shape ({self.n}, 7), got {a.shape}")
        a = _clean_actions(np.ascontiguousarray(a, dtype=float))
        dt = self.cfg.dt
        self.steps += 1
        t = self.steps * dt
        self._command_arm(a, dt)                                       # 1
        close_now = self._command_gripper(a)                           # 2
        self._move_object(dt)                                          # 3
        frames = self._kinematics(dt)                                  # 4
        occluded = self._start_collisions()                            # 5
        T_meas, mask = self._perceive(perceive, frames, occluded, t)   # 6
        dist_prev, rot_prev = self._estimate(T_meas, frames)           # 7
        lifted = (self.phase == PHASE_SETTLE) | (self.phase == PHASE_LIFT) | (self.phase == PHASE_HOLD)
        phase = self.phase.copy()  # the phase the step's contacts happened in
        held, closure_failed = self._grasp_event(close_now, frames, dt, t)  # 8
        if self._worker is not None:
            self._worker.help(self._worker_scenes)
            self.collision = self._worker.wait()
        if self._phys_released.any():  # held in physics while closing: test the pose physics has
            self._recheck_released(np.flatnonzero(self.collision & self._phys_released))
        # the scripted lift carries the object in the hand: its contacts are the judge's business
        self.collision &= ~lifted
        first = self.collision & (self.collision_kind == 0)
        if first.any():  # once per episode: the first collision
            self._classify_collisions(np.flatnonzero(first))
            self.collision_phase[first] = phase[first]
        reward, terms = self._reward(close_now, closure_failed, held, mask, dist_prev, rot_prev)  # 9
        term, trunc = self._terminate(held, t)                         # 10
        self._write_obs()
        return StepResult(self._obs, reward.astype(np.float32), term, trunc, terms)

    # -- 1. arm
    def _command_arm(self, a: np.ndarray, dt: float) -> None:
        """Policy (or scripted lift) joint speeds through the motion-limit profile, integrated."""
        qd_cmd = a[:, :6] * self.cmd_scale
        self.looking = self._looking()
        if self.looking.any():
            e = np.flatnonzero(self.looking)
            qd_cmd[e] = self._look_at_command(e)
        scripted = (self.phase == PHASE_SETTLE) | (self.phase == PHASE_LIFT) | (self.phase == PHASE_HOLD)
        if scripted.any():
            qd_cmd[scripted] = 0.0
            lifting = np.flatnonzero(self.phase == PHASE_LIFT)
            if lifting.size:
                qd_cmd[lifting] = self._lift_command(lifting)
        qvel = self._limiter(self.q, self.qvel, qd_cmd, dt)
        q = self.q + qvel * dt
        at_lim = (q <= self.q_lower) | (q >= self.q_upper)
        self.q = np.clip(q, self.q_lower, self.q_upper)
        self.qvel = np.where(at_lim, 0.0, qvel)

    def _looking(self) -> np.ndarray:
        """(N,) bool: envs the look-at servo moves this step (``lost_control = "look_at"``): the gripper open
        and no fresh pose for longer than the tracker's bridge (the state the step starts from)."""
        if self.cfg.lost_control != "look_at":
            return np.zeros(self.n, bool)
        return (self.phase == PHASE_OPEN) & ~self.has_pose & (self.lost_time > self.cfg.tracker_bridge_s)

    def _look_at_command(self, idx: np.ndarray) -> np.ndarray:
        """Joint speeds (rad/s) of the look-at servo for envs ``idx``: the TCP twist that turns the wrist
        camera onto the EKF mean at a standoff widening with its 3σ radius
        (:func:`karl.estimation.recovery.look_at_joint_velocities`)."""
        from karl.estimation.recovery import look_at_joint_velocities

        _, T_world_tcp, T_world_cam, _ = self._frames(idx)
        return look_at_joint_velocities(self.q[idx], self.T_tool0_tcp, T_world_cam, T_world_tcp[:, :3, 3],
                                        self.ekf.p[idx], self.ekf.v[idx], self.ekf.pos_sigma3[idx],
                                        self._look_at_gains)

    def _lift_command(self, idx: np.ndarray) -> np.ndarray:
        """Joint speeds (rad/s) that move the TCP straight up towards its lift goal, orientation held:
        damped least squares on the flange twist ``[0, 0, v_z, 0, 0, 0]`` (a pure translation moves the TCP
        like the flange, :func:`karl.sim.grasp_physics.dls_joint_velocity`), ``v_z`` P-controlled and capped
        at the profile's TCP speed."""
        from karl.sim.grasp_physics import dls_joint_velocity

        z = self._frames(idx)[1][:, 2, 3]
        vz = np.clip(4.0 * (self._lift_z_goal[idx] - z), 0.0, self.profile.tcp_speed)
        twist = np.zeros(6)
        out = np.empty((idx.size, 6))
        for k, i in enumerate(idx.tolist()):
            twist[2] = vz[k]
            out[k] = dls_joint_velocity(self.q[i], twist)
        return out

    # -- 2. gripper
    def _command_gripper(self, a: np.ndarray) -> np.ndarray:
        """Closure requests: (N,) bool, closures that start this step (the guard may refuse)."""
        want = (a[:, 6] > self.cfg.close_threshold) & (self.phase == PHASE_OPEN) & ~self.looking
        if not want.any():
            return want
        stale = self.lost_time > self.ekf.cfg.grasp_guard.fresh_s
        if self.cfg.grasp_guard:  # the guard judges closures on a stale estimate only
            e = np.flatnonzero(want & stale)
            if e.size:
                refused = e[~self.ekf.guard_of(e)]
                self.premature[refused] += 1
                want[refused] = False
        else:
            self.premature += want & stale
        return want

    # -- 3. object
    def _move_object(self, dt: float) -> None:
        lifted = (self.phase == PHASE_SETTLE) | (self.phase == PHASE_LIFT) | (self.phase == PHASE_HOLD)
        self.motion.step(dt, paused=lifted if lifted.any() else None)  # the mover waits during the lift
        self.T_world_obj_true = make_T_batch(self.motion.p_world_obj, self.motion.q_world_obj)

    # -- 4. kinematics
    def _kinematics(self, dt: float) -> tuple:
        frames = self._frames()
        p_tcp = frames[1][:, :3, 3]
        self._v_tcp = (p_tcp - self.p_tcp_prev) / dt  # m/s, world frame, over the step
        self.tcp_speed = np.linalg.norm(self._v_tcp, axis=1)
        self.peak_tcp_speed = np.maximum(self.peak_tcp_speed, self.tcp_speed)
        self.p_tcp_prev = p_tcp
        self._P_g_cache = frames[3]
        return frames

    # -- 5. collisions
    def _start_collisions(self) -> np.ndarray | None:
        occluded = None
        if self._worker is not None:
            self._write_worker_states()
            self._worker.start()
        elif self._has_obstacles:  # occlusion rays on the way through the MuJoCo pass
            occluded = np.zeros(self._kp_slot.shape[:2], bool)
            self.collision = self._mujoco_pass(occluded)
        else:
            self.collision = self._mujoco_pass()
        return occluded

    # -- 6. perception
    def _perceive(self, perceive: Perceive | None, frames: tuple, occluded, t: float):
        T_world_cam = frames[2]
        if self._blackout_pending.any():
            self._trigger_blackouts(t)
        in_blackout = (t >= self.blackout[:, 0]) & (t < self.blackout[:, 1])
        self.oracle_noise.sample(steps=self.steps)
        if perceive is None:
            T_meas, mask = self._observe(slice(None), self.T_world_obj_true, T_world_cam, occluded)
            mask = mask & ~in_blackout
            pos_err = np.linalg.norm(self.ekf.p - self.T_world_obj_true[:, :3, 3], axis=1)
            rot_err = rotation_angle_between(self.ekf.q, mat_to_quat_batch(self.T_world_obj_true))
            u = kr.uniform(self.keys, self.reacq.attempts, STREAM_REGISTRATION, 1)[:, 0]
            has_pose = self.reacq.step(self.cfg.dt, mask, pos_err, rot_err, u)
        else:  # the rendered pipeline decides tracking and re-registration itself
            T_meas, mask = perceive(self, T_world_cam)
            mask = mask & ~in_blackout
            has_pose = mask
        self.ekf.predict(self.cfg.dt)
        self.ekf.update(T_meas[:, :3, 3], mat_to_quat_batch(T_meas), has_pose)
        self.visible = mask
        self.has_pose = has_pose
        self.lost_time = np.where(has_pose, 0.0, self.lost_time + self.cfg.dt)
        # the tracking-failure clock (karl.task.outcomes): open or reopening, and the object not hidden by a
        # forced blackout, so the clock measures how long a method takes to get the object back once it can
        searching = ((self.phase == PHASE_OPEN) | (self.phase == PHASE_REOPENING)) & ~in_blackout
        self.lost_search_time = np.where(has_pose, 0.0, self.lost_search_time + self.cfg.dt * searching)
        self.ever_lost |= ~mask
        return T_meas, mask

    def _trigger_blackouts(self, t: np.ndarray) -> None:
        """``blackout_trigger = "approach"``: a pending blackout begins now (at ``t`` s) once the episode is
        inside ``blackout_start`` and the gripper is open with its keypoints within the episode's trigger
        distance of the selected grasp's (``dist`` of the step before, m), or at ``blackout_start[1]`` s."""
        lo, hi = self.cfg.blackout_start
        near = (self.phase == PHASE_OPEN) & (self.dist <= self._blackout_dist)
        go = self._blackout_pending & (t >= lo - 1e-9) & (near | (t >= hi - 1e-9))
        if go.any():
            self.blackout[go, 0] = t[go]
            self.blackout[go, 1] = t[go] + self._blackout_dur[go]
            self._blackout_pending[go] = False

    # -- 7. estimate
    def _estimate(self, T_meas: np.ndarray, frames: tuple) -> tuple[np.ndarray, np.ndarray]:
        T_lost = self.ekf.T_world_obj if self.cfg.lost_pose_source == "ekf" else self.T_world_obj_est
        self.T_world_obj_est = np.where(self.has_pose[:, None, None], T_meas, T_lost)
        _, T_world_tcp, _, P_g = frames
        self._select_grasp(slice(None), T_world_tcp)
        self.P_o_prev = self.P_o
        dist_prev, rot_prev = self.dist, self.rot_err
        self.P_o, self.dist, self.rot_err = grasp_errors(
            self.T_world_obj_est, self.T_obj_target, self.kp_tcp, P_g, T_world_tcp
        )
        if self.cfg.lost_target == "view":
            self._recovery_view(P_g, T_world_tcp)
        return dist_prev, rot_prev

    def _recovery_view(self, P_g: np.ndarray, T_world_tcp: np.ndarray) -> None:
        """While the pose is lost beyond the tracker's bridge, aim the observation at a view pose: the
        selected grasp backed off along its approach axis (TCP z) by ``b = b₀ + k · 3σ`` ≤ ``b_max``
        (``EnvConfig.view_backoff``, by default 8 cm + 2 · 3σ ≤ 25 cm), so the wrist camera (looking along
        the approach) takes in the EKF's uncertain region (KARL §IV-B)."""
        lost = ~self.has_pose & (self.lost_time > self.cfg.tracker_bridge_s)
        if not lost.any():
            return
        e = np.flatnonzero(lost)
        sigma = np.nan_to_num(self.ekf.pos_sigma3[e], nan=0.25, posinf=0.25)
        T_back = np.tile(np.eye(4), (e.size, 1, 1))
        b0, gain, bmax = self.cfg.view_backoff
        T_back[:, 2, 3] = -np.clip(b0 + gain * sigma, b0, bmax)
        self.P_o[e], self.dist[e], self.rot_err[e] = grasp_errors(
            self.T_world_obj_est[e], self.T_obj_target[e] @ T_back, self.kp_tcp, P_g[e], T_world_tcp[e]
        )

    # -- 8. grasp event
    def _grasp_event(self, close_now: np.ndarray, frames: tuple, dt: float, t: float):
        """Advance the grasp phases (:mod:`karl.task.grasp_event`); returns (held, closure_failed)."""
        _, T_world_tcp, _, P_g = frames
        n = self.n
        held = np.zeros(n, bool)
        failed = np.zeros(n, bool)
        self.phase_t += dt
        # closures that start now
        if close_now.any():
            s = np.flatnonzero(close_now)
            self.phase[s] = PHASE_CLOSING
            self.phase_t[s] = 0.0
            self.closures[s] += 1
            self.kin_judge.begin(s)
            if self.phys_judge is not None:
                self._note_closure_start(s, frames)
                for i in s.tolist():
                    m = self.motion
                    self.phys_judge.begin(i, self.q[i] - self.qvel[i] * dt, self.qvel[i], m.p_world_obj[i],
                                          m.q_world_obj[i], m.v_world[i], m.w_world[i])
        self.closed = self.phase != PHASE_OPEN
        self.closed &= self.phase != PHASE_REOPENING
        closing = self.phase == PHASE_CLOSING
        if closing.any():
            err_true = closure_errors(self.T_world_obj_true, self.T_world_obj_est, self.T_obj_target, self.kp_tcp,
                                      P_g, self._symmetry)
            rel_speed = np.linalg.norm(self._v_tcp - self.motion.v_world, axis=1)
            several = len(self.objects) > 1
            self.kin_judge.observe(closing, err_true, rel_speed, T_world_tcp=T_world_tcp,
                                   T_world_obj=self.T_world_obj_true, phase_t=self.phase_t, dt=dt,
                                   obj=self.objects if several else self.objects[0], cfg=self.cfg,
                                   object_id=self.object_id if several else None)
        if self.phys_judge is not None:
            self._advance_physics(dt)
        end_close = closing & (self.phase_t >= self.closing_time - 1e-9)
        if end_close.any():
            e = np.flatnonzero(end_close)
            if self.phys_judge is None:
                ok = self.kin_judge.ok[e]
                held[e[ok]] = True
                self.time_to_grasp[e[ok]] = t[e[ok]] + self.lift_time
            else:
                ok = np.array([self.phys_judge.closure_holds(i) for i in e.tolist()], bool)
                self.phase[e[ok]] = PHASE_SETTLE
                self.phase_t[e[ok]] = 0.0
                self._kin_verdict[e] = self.kin_judge.ok[e]
                self._log_closures(e[~ok], False)
            failed[e[~ok]] = True
        if self.phys_judge is not None:
            settle_end = (self.phase == PHASE_SETTLE) & (self.phase_t >= self.cfg.settle_time - 1e-9)
            if settle_end.any():
                e = np.flatnonzero(settle_end)
                self.phase[e] = PHASE_LIFT
                self.phase_t[e] = 0.0
                self._lift_z_goal[e] = T_world_tcp[e, 2, 3] + self.cfg.lift_height
            lift_end = (self.phase == PHASE_LIFT) & (
                (T_world_tcp[:, 2, 3] >= self._lift_z_goal - 0.003)
                | (self.phase_t >= 3.0 * self.cfg.lift_height / self.profile.tcp_speed + 0.5))
            self.phase[lift_end] = PHASE_HOLD
            self.phase_t[lift_end] = 0.0
            hold_end = (self.phase == PHASE_HOLD) & (self.phase_t >= self.cfg.hold_time - 1e-9)
            if hold_end.any():
                e = np.flatnonzero(hold_end)
                ok = np.array([self.phys_judge.hold_verdict(i) for i in e.tolist()], bool)
                self._log_closures(e[ok], True)
                self._log_closures(e[~ok], False)
                held[e[ok]] = True
                self.time_to_grasp[e[ok]] = t[e[ok]]
                failed[e[~ok]] = True
        if failed.any():
            e = np.flatnonzero(failed)
            self.phase[e] = PHASE_REOPENING
            self.phase_t[e] = 0.0
            self.attempts[e] += 1
            if self.phys_judge is not None:
                self._hand_back(e[self._phys_released[e]])
                self.phys_judge.end_all(e)
        reopened = (self.phase == PHASE_REOPENING) & (self.phase_t >= self.closing_time - 1e-9)
        self.phase[reopened] = PHASE_OPEN
        self.phase_t[reopened] = 0.0
        if held.any():  # the episode ends here; a caller that keeps stepping it starts from an open gripper
            e = np.flatnonzero(held)
            self.phase[e] = PHASE_OPEN
            self.phase_t[e] = 0.0
            if self.phys_judge is not None:
                self.phys_judge.end_all(e)
        self.closed = (self.phase != PHASE_OPEN) & (self.phase != PHASE_REOPENING)
        self.closed |= held
        self.success |= held
        return held, failed

    def _hand_back(self, idx: np.ndarray) -> None:
        """A closure that failed after physics took the object (envs ``idx``): the scripted motion goes on
        from where physics left it (its position, inside the motion's box), not from where the script
        would have carried it meanwhile, so the object does not jump when the fingers open.  The
        orientation stays the script's (SE(3) scripts tilt objects; a tipped physics pose would leave the
        script's family).  Keeping the script's height as well put the object, on the first reopening
        step, up to 21 cm from where physics had it, often inside the palm: a collision physics never had
        (`docs/task.md`).  Motions given as closed-form paths of time (arc, sinusoid, conveyor, B-spline,
        spin) keep their path."""
        from karl.sim import motion_families as mf

        m = self.motion
        idx = idx[m.family[idx] == mf.BOUNCE]
        if idx.size:
            p = self._T_world_obj_phys[idx, :3, 3]
            m.p_world_obj[idx] = np.clip(p, m.lower_env[idx], m.upper_env[idx])

    def _note_closure_start(self, s: np.ndarray, frames: tuple) -> None:
        """Keep how the closures of envs ``s`` begin (``_close_start``; physics judge only).  The errors are
        to the selected grasp itself (``self.dist`` may hold the recovery view's instead)."""
        _, T_world_tcp, _, P_g = frames
        _, dist, rot = grasp_errors(self.T_world_obj_est[s], self.T_obj_target[s], self.kp_tcp, P_g[s],
                                    T_world_tcp[s])
        err_true = closure_errors(self.T_world_obj_true[s], self.T_world_obj_est[s], self.T_obj_target[s],
                                  self.kp_tcp, P_g[s], self._symmetry[s])
        rel = np.linalg.norm(self._v_tcp[s] - self.motion.v_world[s], axis=1)
        self._close_start[s] = np.stack([self.steps[s], dist, err_true, rot, rel], axis=1)
        self._close_grasp[s] = self.grasp_idx[s]
        self._close_fresh[s] = self.has_pose[s]

    def _closure_detail(self, i: int) -> dict[str, float | int | bool]:
        """How env ``i``'s closure being judged began: time (s, and the time of this verdict), selected pool
        grasp, the mean gripper-keypoint distance to it on the estimate (``dist_est_m``, the observation's
        distance) and the largest on the true object (``dist_true_m``, the kinematic judge's error), m;
        rotation error on the estimate (rad), speed relative to the object (m/s) and whether the pose was
        fresh (not coasting on the EKF)."""
        step, dist, err_true, rot, rel = self._close_start[i].tolist()
        return {"t_start_s": round(step * self.cfg.dt, 6), "t_judged_s": round(float(self.steps[i]) * self.cfg.dt, 6),
                "grasp_index": int(self._close_grasp[i]),
                "dist_est_m": dist, "dist_true_m": err_true, "rot_err_rad": rot, "rel_speed_m_s": rel,
                "fresh_pose": bool(self._close_fresh[i])}

    def _log_closures(self, idx: np.ndarray, physics_ok: bool) -> None:
        for i in idx.tolist():
            self.closure_log.append((self.names[self.object_id[i]], int(self.episode_index[i]),
                                     bool(self._kin_verdict[i]),
                                     physics_ok, self.phys_judge.reasons.get(i, "")))
            self.closure_details.append(self._closure_detail(i))

    def _advance_physics(self, dt: float) -> None:
        """Step the physics sessions of envs in a closure; lifted objects follow physics."""
        pj = self.phys_judge
        m = self.motion
        self._phys_released[:] = False
        for i in list(pj.sessions):
            ph = int(self.phase[i])
            if ph == PHASE_OPEN or ph == PHASE_REOPENING:
                pj.end(i)
                continue
            st = pj.advance(i, self.q[i], dt, True, m.p_world_obj[i], m.q_world_obj[i], m.v_world[i], m.w_world[i])
            if ph in (PHASE_SETTLE, PHASE_LIFT, PHASE_HOLD) and st.finite:
                self.T_world_obj_true[i] = st.T_world_obj
            elif ph == PHASE_CLOSING and st.released and st.finite:
                self._phys_released[i] = True
                self._T_world_obj_phys[i] = st.T_world_obj

    # -- 9. reward
    def _reward(self, close_now, closure_failed, held, mask, dist_prev, rot_prev):
        x = RewardInputs(
            dist=self.dist, dist_prev=dist_prev, rot_err=self.rot_err, rot_err_prev=rot_prev,
            collision=self.collision, visible=mask, closed=closure_failed, close_ok=np.zeros(self.n, bool),
            grasp_success=held & ~self.collision, qvel=self.qvel,
        )
        reward, terms = self.reward_table(x)
        for k, v in terms.items():
            self.episode_terms[k] += v
        return reward, terms

    # -- 10. termination
    def _terminate(self, held: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        cfg = self.cfg
        outcome = np.full(self.n, OUTCOME_RUNNING)
        term = np.zeros(self.n, bool)
        if cfg.terminate_on_collision:
            term |= self.collision
            outcome[self.collision] = OUTCOME_COLLISION
        # the kinematic judge's success counts only if the lift and hold fit in the time limit
        in_time = ~(self.time_to_grasp > cfg.episode_time + 1e-9)
        ok = held & ~term & in_time
        outcome[ok] = OUTCOME_SUCCESS
        term |= ok
        late = held & ~term & ~in_time
        self.success &= ~late
        if cfg.tracking_failure_after >= 0:
            lost = (self.lost_search_time > cfg.tracking_failure_after) & ~term
            outcome[lost] = OUTCOME_TRACKING
            term |= lost
        if cfg.max_grasp_attempts > 0:
            gf = (self.attempts >= cfg.max_grasp_attempts) & ~term
            outcome[gf] = OUTCOME_GRASP_FAIL
            term |= gf
        trunc = ((self.steps >= cfg.max_steps) | late) & ~term
        outcome[trunc] = OUTCOME_TIMEOUT
        self.outcome = outcome
        return term, trunc

    def close(self) -> None:
        """Stop the collision worker, if any."""
        if self._worker is not None:
            self._worker.close()
            self._worker = None
        if self._blas_limit is not None:
            self._blas_limit.restore_original_limits()
            self._blas_limit = None

    # ------------------------------------------------------------------ views
    def true_T_world_obj(self) -> np.ndarray:
        """Ground-truth object poses (N, 4, 4)."""
        return self.T_world_obj_true.copy()

    def T_world_tcp(self) -> np.ndarray:
        """TCP poses (N, 4, 4)."""
        return self._frames()[1]

    def T_world_cam(self) -> np.ndarray:
        """Wrist camera poses (N, 4, 4), OpenCV convention."""
        return self._frames()[2]
