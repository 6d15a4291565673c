"""The grasp as an event judged in MuJoCo physics, stepped in lock-step with the env.

Reference facts §8 ("success test"): the fingers close at the 2F-85's speed while the policy
keeps acting and the object keeps moving, then the TCP lifts 10 cm and holds 1 s; the grasp
succeeds when both finger pads touch the object, the opening lies within the stroke, the object
rose ≥ 7 cm and the state is finite.  This module is the physics side of that test:

* :class:`GraspPhysics` owns one physics ``MjModel`` of the scene (:func:`karl.sim.scene.build_scene`
  with ``mode="physics"``) for one object, in one of two worlds (``world``): ``"arm"``, the full UR5e +
  parallel-jaw 2F-85, or ``"hand"``, the 2F-85 alone (same fingers, servos, pads, object, table and
  obstacles; no arm links or arm actuators), its base put on the commanded joints' flange pose;
* :meth:`GraspPhysics.begin` starts a :class:`GraspSession` (its own ``MjData``; many can be
  live at once, one per env) from the arm state and the *true* object state;
* :meth:`GraspSession.advance` steps physics for one control period:

  - **arm** (``world="arm"``): the joint position servos track a linear interpolation from the
    current target to ``q_next`` over the period, with velocity feed-forward (``ctrl = q_ref +
    (kv/kp)·q̇_ref`` cancels the servo's ``kv·q̇`` lag), so the physics arm moves as commanded (never
    frozen);
  - **hand** (``world="hand"``): the same joint interpolation, but no servos: every substep starts
    with the gripper base (a heavy free body) on the flange pose ``T_world_base · FK(q_k)`` of the
    interpolated joints, moving at the twist to the next one, so it follows the command exactly
    (:class:`_HandDrive`; ``GraspState.q`` is then the commanded joints);
  - **gripper**: both finger servos' targets move at the 2F-85's opening speed
    (``gripper.speed``, m/s of opening change) towards closed when ``close`` else open;
  - **object**: until the fingers have touched it, it is carried kinematically along its
    scripted motion (``qpos``/``qvel`` set every substep, position interpolated linearly and
    orientation along the geodesic to the given end pose); then it is released to physics
    (contacts, gravity) and the scripted motion is ignored.  ``release="both_pads"`` (default)
    releases it once both pads touch it, ``release="first_touch"`` at the first contact of any
    finger geom (pad or the finger body behind it).  Why both pads: the env's objects float in
    the air, and one pad reaching an off-centre object ``e`` before the other pushes it across for
    ``2e / speed`` (0.13 s at ``e`` = 1 cm) while nothing holds it up, so it falls ~9 cm, out of
    the 37.5 mm pads; whatever carries the real object (hand, conveyor) holds it until the grip
    closes.  Palm or arm contacts never release it (they are collisions, the env's business);

* :meth:`GraspSession.state` reads a :class:`GraspState`; :func:`judge_hold` turns it into a
  :class:`HoldVerdict`.

Opening and stroke.  The old check passed a can held at a 120 mm opening, beyond the 85 mm
stroke, for two reasons: it read the opening from one slide (``max_opening − 2·dx·s₀``, wrong
whenever the two fingers stop at different slides), and pads that start inside an object wider
than the stroke are pushed apart against the slides' open limit, a constraint as soft as the
stiff pad contact, so both slides ran 18 mm past it.  Here the opening is measured between the
pads' inner faces (:meth:`GraspPhysics.pad_opening`), the physics model's open limit is moved in
by ``(max_opening − stroke) / (2·dx)`` ≈ 0.5 mm so the fingers open to the 85 mm stroke rather
than the chord model's 85.9 mm (the kinematic scene is unchanged), the judge requires
``opening ≤ stroke``, and a start with a finger inside the object fails first
(``fingers_inside_object``).

Finger stall.  Each finger has its own position servo; both follow the same closing ramp.  While the
object is still carried and only one pad touches it, the object is as immovable as a wall.  With
``finger_stall = "push"`` (``robot.toml [grasp_judge]``) the touching finger's target keeps ramping,
so its servo winds up against the object towards the 100 N force limit; when the second pad arrives
and the object is released, that stored force hits it at once while the other pad barely presses,
and the kick often throws it out of the pads.  A real 2F-85 drives both fingers through one linkage:
the first pad to meet an object pushes the object (or the arm gives), it winds up no spring.
``"hold"`` stops a finger's target while its pad touches the still-carried object, so at release
both pads press lightly and the grip builds from there at ``kp`` × the slide speed (≈ 300 N/s, full
force 0.33 s later), as on the real gripper once the object stops both fingers.

Frames and units: world frame, metres, radians, seconds; quaternions wxyz; angular velocities
in the world frame (converted to MuJoCo's body-frame free-joint velocity here).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from karl.errors import UnknownNameError
from karl.geometry import quat_to_mat
from karl.geometry.jit import mat_to_quat_batch, njit
from karl.objects.spec import ObjectSpec
from karl.sim.config import FINGER_STALL_RULES, RobotConfig, SceneConfig, load_robot_config
from karl.sim.kinematics import dh_fk
from karl.sim.robot import ARM_JOINTS, FINGER_JOINTS
from karl.sim.scene import build_scene

#: Every reason :func:`judge_hold` can give, in the order it tests them (first failure wins).
HOLD_REASONS = (
    "non_finite",
    "mujoco_warning",
    "fingers_inside_object",
    "no_contact",
    "one_pad",
    "opening_closed",
    "opening_beyond_stroke",
    "not_lifted",
    "held",
)


@dataclass(frozen=True)
class GraspState:
    """One reading of a :class:`GraspSession` (world frame, m, s).

    Attributes:
        t: s of simulated time since :meth:`GraspPhysics.begin`.
        pads_in_contact: how many of the two finger pads touch the object (0, 1 or 2).
        opening: m between the two pads' inner faces along the closing axis.
        T_world_obj: (4, 4) pose of the physics object.
        released: the object has been released to physics (see ``release`` of :class:`GraspPhysics`).
        finite: every ``qpos``/``qvel``/``act`` entry is finite.
        warning: a MuJoCo warning counter (``data.warning[·].number``) rose since ``begin``.
        object_height: m, z of the object frame's origin.
        start_penetration: m, the deepest a finger (pad or finger back) was inside the object
            when the session began (0 when no finger touched it).
        q: (6,) rad, the physics arm's joint angles (the hand world: the commanded ones).
        T_world_tcp: (4, 4) pose of the physics TCP.
    """

    t: float
    pads_in_contact: int
    opening: float
    T_world_obj: np.ndarray
    released: bool
    finite: bool
    warning: bool
    object_height: float
    start_penetration: float
    q: np.ndarray
    T_world_tcp: np.ndarray


@dataclass(frozen=True)
class HoldVerdict:
    """Outcome of :func:`judge_hold`: ``held`` and the first failed test (one of :data:`HOLD_REASONS`)."""

    held: bool
    reason: str


def judge_hold(state: GraspState, z_obj_at_close: float, cfg: RobotConfig | None = None) -> HoldVerdict:
    """The success test on a session's state after lift and hold.

    ``held`` = finite ∧ no MuJoCo warning ∧
    ``start_penetration ≤ grasp_judge.max_start_penetration`` ∧
    both pads touch the object ∧ ``gripper.hold_min_opening ≤ opening ≤ gripper.stroke`` ∧
    ``object_height − z_obj_at_close ≥ grasp_judge.min_rise``.

    The penetration test rejects grasps whose fingers began inside the object (pads on a side
    wider than the stroke, a large offset along the closing axis): MuJoCo's recovery from such
    a state can wedge the object between the pads, which no real gripper could reach.

    Args:
        state: the session's state at the end of the hold.
        z_obj_at_close: m, the object's height when closing began.
        cfg: robot config (``gripper`` and ``grasp_judge`` tables); the built-in one when None.
    Returns:
        The verdict; ``reason`` names the first failed test in :data:`HOLD_REASONS` order, or ``"held"``.
    """
    cfg = cfg or load_robot_config()
    g = cfg.gripper
    if not state.finite or not np.isfinite(state.opening) or not np.isfinite(state.object_height):
        return HoldVerdict(False, "non_finite")
    if state.warning:
        return HoldVerdict(False, "mujoco_warning")
    if state.start_penetration > cfg.grasp_judge.max_start_penetration:
        return HoldVerdict(False, "fingers_inside_object")
    if state.pads_in_contact == 0:
        return HoldVerdict(False, "no_contact")
    if state.pads_in_contact == 1:
        return HoldVerdict(False, "one_pad")
    if state.opening < g.hold_min_opening:
        return HoldVerdict(False, "opening_closed")
    if state.opening > g.stroke:
        return HoldVerdict(False, "opening_beyond_stroke")
    if state.object_height - z_obj_at_close < cfg.grasp_judge.min_rise:
        return HoldVerdict(False, "not_lifted")
    return HoldVerdict(True, "held")


# --------------------------------------------------------------------------- arm motion helpers


def flange_jacobian(q: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """(6, 6) Jacobian of the flange (``tool0``) twist (linear; angular) in the base frame, by differences."""
    q = np.asarray(q, float)
    T0 = dh_fk(q[None])[0]
    Ts = dh_fk(q[None] + eps * np.eye(6))
    J = np.zeros((6, 6))
    J[:3] = ((Ts[:, :3, 3] - T0[:3, 3]) / eps).T
    for k in range(6):
        dR = Ts[k, :3, :3] @ T0[:3, :3].T
        J[3:, k] = 0.5 * np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / eps
    return J


def dls_joint_velocity(q: np.ndarray, twist: np.ndarray, damping: float = 0.05) -> np.ndarray:
    """Joint speeds (6,) rad/s for a flange twist (6,) (m/s; rad/s, base frame).

    Damped least squares: ``q̇ = Jᵀ(JJᵀ + λ²I)⁻¹ v`` with ``λ = damping``.

    A pure translation of the flange is the same translation of the TCP (it moves with no rotation).
    """
    J = flange_jacobian(q)
    return J.T @ np.linalg.solve(J @ J.T + damping**2 * np.eye(6), np.asarray(twist, float))


def lift_profile(t: np.ndarray | float, height: float, speed: float, accel: float) -> np.ndarray:
    """Height (m) reached after ``t`` s of a rest-to-rest trapezoidal lift of ``height`` m.

    Peak speed ``speed`` (m/s) and acceleration ``accel`` (m/s²); triangular when the lift is too
    short to reach ``speed``.  Total duration: :func:`lift_duration`.
    """
    t = np.asarray(t, float)
    v = min(speed, float(np.sqrt(accel * height)))
    ta = v / accel
    T = lift_duration(height, speed, accel)
    up = 0.5 * accel * np.clip(t, 0, ta) ** 2
    cruise = v * np.clip(t - ta, 0, T - 2 * ta)
    down_t = np.clip(t - (T - ta), 0, ta)
    down = v * down_t - 0.5 * accel * down_t**2
    return np.minimum(up + cruise + down, height)


def lift_duration(height: float, speed: float, accel: float) -> float:
    """Duration (s) of :func:`lift_profile`."""
    v = min(speed, float(np.sqrt(accel * height)))
    return height / v + v / accel


# --------------------------------------------------------------------------- physics world

#: When a carried object is released to physics (see :class:`GraspPhysics`).
RELEASE_RULES = ("both_pads", "first_touch")
#: What moves the gripper in physics (see :class:`GraspPhysics`).
WORLDS = ("arm", "hand")


def _as_slice(idx: np.ndarray) -> slice | np.ndarray:
    """A slice for consecutive indices (cheaper to assign through), else the indices."""
    idx = np.asarray(idx, int)
    if idx.size and np.array_equal(idx, np.arange(idx[0], idx[0] + idx.size)):
        return slice(int(idx[0]), int(idx[0]) + idx.size)
    return idx


#: One per-substep write of a drive: ``data.<field>[selector] = values[k]`` before substep ``k``
#: (field ``"ctrl"``, ``"qpos"`` or ``"qvel"``).
_Write = tuple[str, "slice | np.ndarray", np.ndarray]


def _vee(M: np.ndarray) -> np.ndarray:
    """(..., 3) axial vector of the skew part of (..., 3, 3) matrices (the rotation vector of a small rotation)."""
    return 0.5 * np.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0],
                           M[..., 1, 0] - M[..., 0, 1]], -1)


class _ArmDrive:
    """The arm world's drive: the UR5e's joint position servos track the commanded joints.

    Servo targets move linearly from the current target to ``q_next`` over the period, with velocity
    feed-forward (``ctrl = q_ref + (kv/kp)·q̇_ref`` cancels the servo's ``kv·q̇`` lag).
    """

    def __init__(self, model: mujoco.MjModel, info) -> None:
        act = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, f"{j}_pos")
                        for j in ARM_JOINTS])
        self._act, self._ctrl = act, _as_slice(act)
        self._qpos, self._dof = info.arm_qpos_adr, info.arm_dof_adr
        # position servo: force = kp (ctrl − q) − kv q̇  →  feed-forward ctrl = q_ref + (kv/kp) q̇_ref
        self._ff = -model.actuator_biasprm[act, 2] / model.actuator_gainprm[act, 0]

    def start(self, d: mujoco.MjData, q: np.ndarray, qvel: np.ndarray) -> None:
        """Arm at ``q`` (6,) rad moving at ``qvel`` (6,) rad/s, servos on it."""
        d.qpos[self._qpos] = q
        d.qvel[self._dof] = qvel
        d.ctrl[self._act] = q + self._ff * qvel

    def writes(self, d: mujoco.MjData, q0: np.ndarray, q1: np.ndarray, n: int, dt: float) -> list[_Write]:
        """The servo targets (n, 6) rad of ``n`` substeps of ``dt`` s from target ``q0`` to ``q1``."""
        dq = q1 - q0
        return [("ctrl", self._ctrl, q0 + np.outer(np.arange(1, n + 1) / n, dq) + self._ff * dq / (n * dt))]

    def joints(self, d: mujoco.MjData, q_cmd: np.ndarray) -> np.ndarray:
        """(6,) rad, the physics arm's joint angles."""
        return d.qpos[self._qpos].copy()


#: The hand world's free joint on ``gripper_base``.
HAND_JOINT = "hand_free"
#: Factor on the hand world's gripper-base mass and inertia.  Its pose is put back on the flange pose at
#: every substep, so whatever the contacts move it by within one substep is slip: at the gripper's own
#: 0.9 kg and 0.002 kg·m² a held soda can's weight turned the hand by ~0.7 mrad per substep and the can
#: slid out of the pads at ~3 cm/s.  Heavy, the hand is as stiff as a position-controlled body can be.
HAND_INERTIA_SCALE = 1e4


def _free_hand(spec: mujoco.MjSpec) -> None:
    """Give the hand mount's gripper base a free joint (its pose is set every substep) and make it heavy
    (:data:`HAND_INERTIA_SCALE`; its gravity is compensated as the arm's is)."""
    base = spec.body("gripper_base")
    base.add_freejoint(name=HAND_JOINT)
    base.mass *= HAND_INERTIA_SCALE
    base.inertia = np.asarray(base.inertia) * HAND_INERTIA_SCALE


class _HandDrive:
    """The hand world's drive: the gripper base, a free body, is put on the flange pose of the commanded
    joints at every substep.

    The joints are interpolated as the arm world's servo targets are (linearly from the current target to
    ``q_next`` over the period); substep ``k`` of ``n`` starts at the flange pose ``T_world_base · FK(q_k)``
    of ``q_k = q0 + (k/n)(q1 − q0)`` (:func:`~karl.sim.kinematics.dh_fk`, base translated to
    ``robot.toml arm.base_pos``) moving at the twist that reaches ``FK(q_{k+1})`` by its end.  The body
    carries that velocity into the contacts (a mocap body would meet them at rest, so friction could not
    lift the object).  Contact forces act on the hand within a substep only; the next one puts it back.
    """

    def __init__(self, model: mujoco.MjModel, robot_cfg: RobotConfig) -> None:
        j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, HAND_JOINT)
        a, v = int(model.jnt_qposadr[j]), int(model.jnt_dofadr[j])
        self._qpos, self._qvel = slice(a, a + 7), slice(v, v + 6)
        self._base = np.asarray(robot_cfg.arm.base_pos, float)

    def flange_poses(self, q: np.ndarray) -> np.ndarray:
        """(N, 4, 4) world flange (``tool0``) poses for joint angles ``q`` (N, 6) rad."""
        T = dh_fk(q)
        T[:, :3, 3] += self._base
        return T

    def _hand_writes(self, d: mujoco.MjData, T: np.ndarray, dt: float) -> list[_Write]:
        """Free-joint state (qpos 7, qvel 6) at the start of each step that moves the hand through the
        world flange poses ``T`` (N + 1, 4, 4), ``dt`` s apart: position m, quaternion wxyz, linear velocity
        m/s (world), angular velocity rad/s (body frame, as MuJoCo's free joint takes it)."""
        R = T[:, :3, :3]
        v = (T[1:, :3, 3] - T[:-1, :3, 3]) / dt
        w_body = _vee(np.swapaxes(R[:-1], 1, 2) @ R[1:]) / dt  # R_kᵀ R_{k+1}
        qpos = np.concatenate([T[:-1, :3, 3], mat_to_quat_batch(T[:-1])], axis=1)
        return [("qpos", self._qpos, qpos), ("qvel", self._qvel, np.concatenate([v, w_body], axis=1))]

    def start(self, d: mujoco.MjData, q: np.ndarray, qvel: np.ndarray) -> None:
        """Hand on the flange pose of ``q`` (6,) rad, moving as the flange does at ``qvel`` (6,) rad/s."""
        h = 1e-4  # s, difference step of the velocity
        for field, sel, vals in self._hand_writes(d, self.flange_poses(np.stack([q, q + h * qvel])), h):
            getattr(d, field)[sel] = vals[0]

    def writes(self, d: mujoco.MjData, q0: np.ndarray, q1: np.ndarray, n: int, dt: float) -> list[_Write]:
        """The hand's free-joint state at the start of each of ``n`` substeps of ``dt`` s, the joints moving
        linearly from ``q0`` to ``q1`` (rad)."""
        q = q0 + np.outer(np.arange(n + 1) / n, q1 - q0)
        return self._hand_writes(d, self.flange_poses(q), dt)

    def joints(self, d: mujoco.MjData, q_cmd: np.ndarray) -> np.ndarray:
        """(6,) rad: the commanded joint angles (the hand follows them exactly)."""
        return np.array(q_cmd, float)


class GraspPhysics:
    """One physics model of the scene for one object; hands out :class:`GraspSession` s.

    Args:
        obj: the target object (its collision parts are what the pads touch).
        scene: ``"simple"`` or ``"complex"`` (obstacles).
        robot_cfg: robot config; the built-in one when None.
        release: when a carried object is released to physics: ``"both_pads"`` (both pads touch
            it) or ``"first_touch"`` (any finger geom touches it).
        stall: while the object is carried and one pad touches it (the other not yet): ``"push"``
            keeps ramping that finger's servo target, ``"hold"`` holds it (see the module docstring,
            "Finger stall"); ``None`` takes ``robot_cfg.grasp_judge.finger_stall``.
        world: what moves the gripper: ``"arm"`` (the full UR5e, its joint servos tracking the
            commanded joints) or ``"hand"`` (the gripper alone, put on the commanded joints' flange pose
            every substep: no arm links, no arm dynamics; see :class:`_HandDrive`).  Fingers, pads,
            object, table and obstacles are the same in both.
    """

    def __init__(
        self,
        obj: ObjectSpec,
        scene: str = "simple",
        *,
        robot_cfg: RobotConfig | None = None,
        release: str = "both_pads",
        world: str = "arm",
        stall: str | None = None,
    ) -> None:
        if release not in RELEASE_RULES:
            raise UnknownNameError("release rule", release, RELEASE_RULES)
        if world not in WORLDS:
            raise UnknownNameError("grasp physics world", world, WORLDS)
        self.release = release
        self.world = world
        self.cfg = robot_cfg or load_robot_config()
        self.stall = self.cfg.grasp_judge.finger_stall if stall is None else stall
        if self.stall not in FINGER_STALL_RULES:
            raise UnknownNameError("finger stall rule", self.stall, FINGER_STALL_RULES)
        self.obj = obj
        hand = world == "hand"
        self.model, self.info = build_scene(
            obj, SceneConfig(object=obj.name, scene=scene, visual=False), mode="physics", robot_cfg=self.cfg,
            mount=world, decorate=_free_hand if hand else None,
        )
        m, info, geo = self.model, self.info, self.info.gripper
        # A blown-up state stays visible (non-finite, warning counted) instead of MuJoCo silently
        # resetting the data to qpos0, which would look like a plausible state.
        m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
        J = mujoco.mjtObj
        ax = geo.pad_closed[0] - geo.pad_open[0]
        #: |d opening / d slide| / 2: each slide moves its pad's inner face by ``dx`` per metre.
        self._dx = float(abs(ax[0]) / np.linalg.norm(ax))
        #: slide displacement (m) where the opening equals the stroke: the physics model's open stop
        self.slide_open = max(0.0, (geo.max_opening - self.cfg.gripper.stroke) / (2 * self._dx))
        self.slide_closed = geo.slide_travel
        #: slide speed (m/s) that changes the opening at ``gripper.speed``
        self.slide_rate = self.cfg.gripper.speed / (2 * self._dx)
        fj = np.array([mujoco.mj_name2id(m, J.mjOBJ_JOINT, j) for j in FINGER_JOINTS])
        m.jnt_range[fj, 0] = self.slide_open
        m.actuator_ctrlrange[info.gripper_actuators, 0] = self.slide_open
        self._dt = float(m.opt.timestep)
        self._drive = _HandDrive(m, self.cfg) if hand else _ArmDrive(m, info)
        self._grip_ctrl = _as_slice(info.gripper_actuators)
        self._gripper_base = mujoco.mj_name2id(m, J.mjOBJ_BODY, "gripper_base")
        self._pad_half = float(geo.pad_half[1])  # pad half thickness along the closing axis
        self._geom_is_finger = info.geom_is_pad.copy()  # pads + finger backs
        self._geom_is_obj = info.geom_is_object.copy()
        self._pad_of_geom = np.full(m.ngeom, -1, int)
        self._pad_of_geom[info.pad_geoms] = [0, 1]

    @property
    def dt(self) -> float:
        """Physics timestep (s)."""
        return self._dt

    @property
    def closing_time(self) -> float:
        """s for the 2F-85 to close its full stroke: ``gripper.stroke / gripper.speed``."""
        return self.cfg.gripper.stroke / self.cfg.gripper.speed

    def begin(
        self,
        q: np.ndarray,
        qvel: np.ndarray,
        p_world_obj: np.ndarray,
        q_world_obj: np.ndarray,
        v_world_obj: np.ndarray,
        w_world_obj: np.ndarray,
    ) -> GraspSession:
        """Start a session: arm at ``q`` (6,) rad moving at ``qvel`` (6,) rad/s, fingers open, object
        at ``p_world_obj`` (3,) m / ``q_world_obj`` (4,) wxyz moving at ``v_world_obj`` (3,) m/s and
        ``w_world_obj`` (3,) rad/s (world frame)."""
        return GraspSession(self, q, qvel, p_world_obj, q_world_obj, v_world_obj, w_world_obj)

    def pad_opening(self, data: mujoco.MjData) -> float:
        """m between the pads' inner faces along the gripper's closing axis (from ``data``'s geom poses)."""
        x = data.xmat[self._gripper_base].reshape(3, 3)[:, 0]
        p0, p1 = data.geom_xpos[self.info.pad_geoms]
        return float((p0 - p1) @ x - 2 * self._pad_half)


class GraspSession:
    """One grasp in progress (its own ``MjData``); made by :meth:`GraspPhysics.begin`.

    ``data`` is public so callers (and tests) can inspect or perturb the physics state.
    """

    def __init__(
        self, physics: GraspPhysics, q, qvel, p_world_obj, q_world_obj, v_world_obj, w_world_obj
    ) -> None:
        self.physics = ph = physics
        m, info = ph.model, ph.info
        self.data = d = mujoco.MjData(m)
        self._warn0 = self._warnings()
        q = np.asarray(q, float).reshape(6)
        d.qpos[:] = info.home_qpos
        ph._drive.start(d, q, np.asarray(qvel, float).reshape(6))
        d.qpos[info.finger_qpos_adr] = ph.slide_open
        self._slide_cmd = np.full(2, ph.slide_open)  # per finger servo
        d.ctrl[info.gripper_actuators] = ph.slide_open
        self._q_target = q.copy()
        self._p_obj = np.asarray(p_world_obj, float).reshape(3).copy()
        self._q_obj = np.asarray(q_world_obj, float).reshape(4) / np.linalg.norm(q_world_obj)
        self._set_object(self._p_obj, self._q_obj, v_world_obj, w_world_obj)
        self.released = False
        mujoco.mj_forward(m, d)
        self.released = self._release_now()
        #: most pads seen touching the object at the end of any control period
        self.max_pads_in_contact = self._pad_count()
        #: deepest finger–object penetration (m) at begin
        self.start_penetration = self._finger_penetration()

    # ------------------------------------------------------------------ stepping
    def advance(
        self,
        q_next: np.ndarray,
        duration: float,
        close: bool,
        p_obj_scripted: np.ndarray | None = None,
        q_obj_scripted: np.ndarray | None = None,
        v_obj: np.ndarray | None = None,
        w_obj: np.ndarray | None = None,
    ) -> GraspState:
        """Step physics for one control period of ``duration`` s.

        Args:
            q_next: (6,) rad, the arm's joint target at the end of the period (the servo targets, or the
                hand world's joints, move linearly from the current target to it).
            duration: s, rounded to whole physics steps (at least one).
            close: drive the fingers closed at the 2F-85's speed (else open).
            p_obj_scripted, q_obj_scripted: the object's scripted pose (m; wxyz) at the end of the
                period, used while it is still carried; None continues at ``v_obj``/``w_obj``.
            v_obj, w_obj: its scripted linear (m/s) and angular (rad/s) velocity, world frame; None
                derives them from the pose change.  All object arguments are ignored once released.
        Returns:
            :meth:`state` at the end of the period.
        """
        ph, d, m, info = self.physics, self.data, self.physics.model, self.physics.info
        dt = ph.dt
        n = max(1, int(round(duration / dt)))
        T = n * dt
        q_next = np.asarray(q_next, float).reshape(6)
        oa, od = info.object_qpos_adr, info.object_dof_adr
        carry = not self.released
        if carry:
            p0, q0 = self._p_obj, self._q_obj
            v = None if v_obj is None else np.asarray(v_obj, float).reshape(3)
            w = None if w_obj is None else np.asarray(w_obj, float).reshape(3)
            if p_obj_scripted is None:
                p1 = p0 + T * (v if v is not None else 0.0)
            else:
                p1 = np.asarray(p_obj_scripted, float).reshape(3)
            if q_obj_scripted is None:
                q1 = q0.copy()
                if w is not None:
                    mujoco.mju_quatIntegrate(q1, quat_to_mat(q0).T @ w, T)
            else:
                q1 = np.asarray(q_obj_scripted, float) / np.linalg.norm(q_obj_scripted)
            r_local = np.zeros(3)  # rotation q0 → q1 in q0's frame
            mujoco.mju_subQuat(r_local, q1, q0)
            v_lin = (p1 - p0) / T if v is None else v
            w_body = r_local / T if w is None else quat_to_mat(q0).T @ w  # free joint: body-frame ω
            dp = p1 - p0
            qk = np.empty(4)
        # what each substep writes first: the robot's motion (the drive's), the finger servos' ramp (n,)
        sign = 1.0 if close else -1.0
        hold = close and carry and ph.stall == "hold"  # per-substep finger commands, see stall
        slide = self._slide_cmd[None] + sign * ph.slide_rate * dt * np.arange(1, n + 1)[:, None]
        slide = np.clip(slide, ph.slide_open, ph.slide_closed)
        if not hold:
            self._slide_cmd = slide[-1].copy()
        # ctrl as whole rows (n, nu), one write per substep; mj_step never changes ctrl, so the entries no
        # drive writes keep their values
        ctrl = np.repeat(d.ctrl[None], n, axis=0)
        ctrl[:, ph._grip_ctrl] = slide
        state_writes = []
        for field, sel, vals in ph._drive.writes(d, self._q_target, q_next, n, dt):
            if field == "ctrl":
                ctrl[:, sel] = vals
            else:
                state_writes.append((getattr(d, field), sel, vals))
        d_ctrl = d.ctrl
        obj_pos, obj_quat = d.qpos[oa : oa + 3], d.qpos[oa + 3 : oa + 7]
        obj_vel = d.qvel[od : od + 6]
        if carry:
            vel6 = np.concatenate([v_lin, w_body])
            pos = p0 + (np.arange(n) / n)[:, None] * dp  # substep k starts at fraction k / n of the way
        cmd, touch, step_f = self._slide_cmd, [False, False], ph.slide_rate * dt
        for k in range(n):
            d_ctrl[:] = ctrl[k]
            if hold:
                for f in (0, 1):
                    if not (carry and touch[f]):
                        cmd[f] = min(cmd[f] + step_f, ph.slide_closed)
                d_ctrl[ph._grip_ctrl] = cmd
            for arr, sel, vals in state_writes:
                arr[sel] = vals[k]
            if carry:
                obj_pos[:] = pos[k]
                qk[:] = q0
                mujoco.mju_quatIntegrate(qk, r_local, k / n)
                obj_quat[:] = qk
                obj_vel[:] = vel6
            mujoco.mj_step(m, d)
            if hold and carry:
                touch[0], touch[1] = self._finger_contacts()[:2]  # (False, False) without contacts
            if carry and d.ncon and self._release_now():
                carry = False
                self.released = True
        if carry:  # still carried: end exactly on the scripted pose
            d.qpos[oa : oa + 3] = p1
            d.qpos[oa + 3 : oa + 7] = q1
        if not self.released:
            self._p_obj, self._q_obj = p1, q1
        self._q_target = q_next
        st = self.state()
        self.max_pads_in_contact = max(self.max_pads_in_contact, st.pads_in_contact)
        return st

    # ------------------------------------------------------------------ readings
    def state(self) -> GraspState:
        """The session's current :class:`GraspState`."""
        ph, d, info = self.physics, self.data, self.physics.info
        oa = info.object_qpos_adr
        finite = _all_finite(d.qpos, d.qvel, d.act)
        T_obj = np.full((4, 4), np.nan)
        if finite:
            quat = d.qpos[oa + 3 : oa + 7] / np.linalg.norm(d.qpos[oa + 3 : oa + 7])
            R = np.empty(9)
            mujoco.mju_quat2Mat(R, quat)
            T_obj[:3, :3] = R.reshape(3, 3)
            T_obj[:3, 3] = d.qpos[oa : oa + 3]
            T_obj[3] = (0.0, 0.0, 0.0, 1.0)
        tcp = info.tcp_site
        T_tcp = np.eye(4)
        T_tcp[:3, :3] = d.site_xmat[tcp].reshape(3, 3)
        T_tcp[:3, 3] = d.site_xpos[tcp]
        return GraspState(
            t=float(d.time),
            pads_in_contact=self._pad_count(),
            opening=ph.pad_opening(d),
            T_world_obj=T_obj,
            released=self.released,
            finite=finite,
            warning=bool(np.any(self._warnings() > self._warn0)),
            object_height=float(d.qpos[oa + 2]),
            start_penetration=float(self.start_penetration),
            q=ph._drive.joints(d, self._q_target),
            T_world_tcp=T_tcp,
        )

    # ------------------------------------------------------------------ internals
    def _set_object(self, p, quat, v, w) -> None:
        d, info = self.data, self.physics.info
        oa, od = info.object_qpos_adr, info.object_dof_adr
        d.qpos[oa : oa + 3] = p
        d.qpos[oa + 3 : oa + 7] = quat
        d.qvel[od : od + 3] = np.asarray(v, float).reshape(3)
        d.qvel[od + 3 : od + 6] = quat_to_mat(quat).T @ np.asarray(w, float).reshape(3)

    def _warnings(self) -> np.ndarray:
        return np.array(self.data.warning.number, copy=True)

    def _finger_contacts(self) -> tuple[bool, bool, int, float]:
        """Of the finger–object contacts (a finger geom, pad or back, against an object geom): whether
        pad 0 and pad 1 are among them, how many there are, and the deepest penetration (m; 0 when
        there are none, inf when a depth is not finite)."""
        d, ph = self.data, self.physics
        n = d.ncon
        if n == 0:
            return False, False, 0, 0.0
        c = d.contact
        return _finger_contact_summary(c.geom, c.dist, n, ph._geom_is_finger, ph._geom_is_obj, ph._pad_of_geom)

    def _release_now(self) -> bool:
        p0, p1, count, _ = self._finger_contacts()
        if self.physics.release == "first_touch":
            return count > 0
        return p0 and p1

    def _finger_penetration(self) -> float:
        return self._finger_contacts()[3]

    def _pad_count(self) -> int:
        p0, p1, _, _ = self._finger_contacts()
        return int(p0) + int(p1)


@njit
def _all_finite(a, b, c) -> bool:
    """Every entry of the 1-D arrays ``a``, ``b`` and ``c`` is finite."""
    for x in (a, b, c):
        for k in range(x.shape[0]):
            if not np.isfinite(x[k]):
                return False
    return True


@njit
def _finger_contact_summary(geom, dist, n, is_finger, is_obj, pad_of_geom):
    """One pass over the first ``n`` contacts (``geom`` (≥ n, 2) geom ids, ``dist`` (≥ n,) m, < 0 =
    penetration) for the finger–object ones: ``(pad 0 touches, pad 1 touches, count, depth)`` with
    ``depth`` = max(0, deepest penetration), or inf when a depth is not finite (see
    :meth:`GraspSession._finger_contacts`)."""
    p0 = False
    p1 = False
    count = 0
    deep = 0.0
    finite = True
    for c in range(n):
        g0 = geom[c, 0]
        g1 = geom[c, 1]
        if is_finger[g0] and is_obj[g1]:
            f = g0
        elif is_finger[g1] and is_obj[g0]:
            f = g1
        else:
            continue
        count += 1
        depth = -dist[c]
        if not np.isfinite(depth):
            finite = False
        elif depth > deep:
            deep = depth
        k = pad_of_geom[f]
        if k == 0:
            p0 = True
        elif k == 1:
            p1 = True
    return p0, p1, count, deep if finite else np.inf


__all__ = [
    "HOLD_REASONS",
    "RELEASE_RULES",
    "WORLDS",
    "GraspPhysics",
    "GraspSession",
    "GraspState",
    "HoldVerdict",
    "dls_joint_velocity",
    "flange_jacobian",
    "judge_hold",
    "lift_duration",
    "lift_profile",
]
