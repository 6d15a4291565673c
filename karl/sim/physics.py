"""Physics-mode confirmation of a closure: the gripper really closes and lifts the object.

Used by the batched env when ``physics_check = true`` (evaluation) and by ``karl run``.
Sequence, in a MuJoCo physics model of the same scene (gravity, contacts, actuators):

1. **Close** (``close_time`` s): the gripper servo target ramps from open to closed at the
   2F-85's speed.  The object follows its scripted velocity (carried kinematically) until
   both finger pads touch it with ≥ 80 % of the grip force, then it is released to physics
   (the reference facts' "carried until contact" default, with the force build-up included).
2. **Stabilise** (``settle_time`` s): the short pause before lifting (KARL §IV-C).
3. **Lift** (``lift_height`` m, at most ``lift_speed`` m/s): the joint position servos' targets
   move at
   damped-least-squares ``q̇ = Jᵀ(JJᵀ + λ²I)⁻¹ v`` for a vertical TCP motion to the goal height.
4. **Hold** (``hold_time`` s).

The grasp *holds* when, at the end, the object rose by ≥ 70% of the lift height, the finger
opening stays above ``gripper.hold_min_opening`` (the paper's finger-position test: closed
past the object means nothing is held) and both pads still touch the object.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from karl.objects.spec import ObjectSpec
from karl.sim.config import SceneConfig, load_robot_config
from karl.sim.kinematics import dh_fk
from karl.sim.scene import build_scene


@dataclass
class GraspCheckResult:
    held: bool
    lift: float  # m the object rose
    opening: float  # m between the pads at the end
    contact_both: bool  # both pads touched the object during closing


def _jacobian(q: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """(6, 6) geometric-ish Jacobian of the flange (linear; angular from small rotations)."""
    T0 = dh_fk(q[None])[0]
    Ts = dh_fk(q[None] + eps * np.eye(6))
    J = np.zeros((6, 6))
    J[:3] = ((Ts[:, :3, 3] - T0[:3, 3]) / eps).T
    for k in range(6):
        dR = Ts[k, :3, :3] @ T0[:3, :3].T
        J[3:, k] = 0.5 * np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / eps
    return J


class PhysicsGraspCheck:
    """Reusable physics scene for closure checks of one object."""

    def __init__(
        self,
        obj: ObjectSpec,
        scene: str = "simple",
        *,
        close_time: float = 0.8,
        settle_time: float = 0.2,
        lift_height: float = 0.10,
        lift_speed: float = 0.10,
        hold_time: float = 0.5,
    ) -> None:
        self.model, self.info = build_scene(obj, SceneConfig(object=obj.name, scene=scene, visual=False), mode="physics")
        self.data = mujoco.MjData(self.model)
        self.cfg = load_robot_config()
        self.close_time = close_time
        self.settle_time = settle_time
        self.lift_height = lift_height
        self.lift_speed = lift_speed
        self.hold_time = hold_time
        m = self.model
        self._arm_act = np.array(
            [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"{j}_pos") for j in (
                "shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint",
                "wrist_1_joint", "wrist_2_joint", "wrist_3_joint")]
        )
        self._pads = set(self.info.pad_geoms.tolist())
        self._obj_geoms = set(self.info.object_geoms.tolist())

    def _pad_contacts(self) -> set[int]:
        d = self.data
        touching = set()
        for c in d.contact[: d.ncon]:
            g1, g2 = int(c.geom1), int(c.geom2)
            if g1 in self._pads and g2 in self._obj_geoms:
                touching.add(g1)
            elif g2 in self._pads and g1 in self._obj_geoms:
                touching.add(g2)
        return touching

    def check(
        self, q: np.ndarray, p_world_obj: np.ndarray, q_world_obj: np.ndarray, v_world: np.ndarray | None = None
    ) -> GraspCheckResult:
        """Run close → stabilise → lift → hold from arm angles ``q`` (rad) and the object pose (world)."""
        m, d, info = self.model, self.data, self.info
        mujoco.mj_resetData(m, d)
        d.qpos[:] = info.home_qpos
        d.qpos[info.arm_qpos_adr] = q
        oa, od = info.object_qpos_adr, info.object_dof_adr
        d.qpos[oa : oa + 3] = p_world_obj
        d.qpos[oa + 3 : oa + 7] = q_world_obj
        v = np.zeros(3) if v_world is None else np.asarray(v_world, float)
        mujoco.mj_forward(m, d)
        dt = m.opt.timestep
        q_target = np.asarray(q, float).copy()
        travel = info.gripper.slide_travel
        carried = True
        both = False
        fa = info.finger_qpos_adr[0]
        # 1. close (object carried until both pads touch it)
        for k in range(int(self.close_time / dt)):
            d.ctrl[info.gripper_actuators] = min(travel, (k + 1) * dt * self.cfg.gripper.speed)
            d.ctrl[self._arm_act] = q_target
            if carried:
                d.qpos[oa : oa + 3] += v * dt
                d.qvel[od : od + 3] = v
                d.qvel[od + 3 : od + 6] = 0.0
            mujoco.mj_step(m, d)
            if carried and len(self._pad_contacts()) == 2:
                both = True
                # release once the grip force has built up (the servo needs a few cm of
                # overshoot); releasing at first touch would let the object drop meanwhile
                if np.all(np.abs(d.actuator_force[info.gripper_actuators]) >= 0.8 * self.cfg.gripper.force):
                    carried = False
        # 2. stabilise
        for _ in range(int(self.settle_time / dt)):
            d.ctrl[info.gripper_actuators] = travel
            d.ctrl[self._arm_act] = q_target
            mujoco.mj_step(m, d)
        z0 = float(d.qpos[oa + 2])
        # 3. lift: servo the TCP to lift_height above its start (P-control, speed-limited),
        #    damped-least-squares joint speeds; 4. hold at the top.
        z_goal = float(d.site_xpos[info.tcp_site][2]) + self.lift_height
        n_lift = int(2.0 * self.lift_height / self.lift_speed / dt)
        for k in range(n_lift + int(self.hold_time / dt)):
            if k % 5 == 0:
                J = _jacobian(q_target)
                vz = np.clip(4.0 * (z_goal - float(d.site_xpos[info.tcp_site][2])), -self.lift_speed, self.lift_speed)
                twist = np.array([0.0, 0.0, vz, 0.0, 0.0, 0.0])
                qd = J.T @ np.linalg.solve(J @ J.T + 0.05**2 * np.eye(6), twist)
            q_target = q_target + qd * dt
            d.ctrl[self._arm_act] = q_target
            d.ctrl[info.gripper_actuators] = travel
            mujoco.mj_step(m, d)
        lift = float(d.qpos[oa + 2]) - z0
        opening = float(info.gripper.opening(d.qpos[fa]))
        between = len(self._pad_contacts()) == 2  # still pinched by both pads
        held = lift >= 0.7 * self.lift_height and opening > self.cfg.gripper.hold_min_opening and between
        return GraspCheckResult(bool(held), lift, opening, both)
