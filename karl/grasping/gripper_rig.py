"""A light MuJoCo rig for grasp checks: the 2F-85 fixed in space, one free object, a movable table.

The gripper is the simulator's own parallel-jaw model, added with
:func:`karl.sim.robot.add_gripper` (same pads, finger backs, palm collision mesh,
actuator, force limit), mounted on a static body at the world origin: **the world frame
is the gripper base frame** (z = approach, x = closing axis) and the TCP sits at
``gripper.tcp``.  The object is free; the table is a mocap box used only for
kinematic collision checks (it is parked far away during physics trials).

Instead of moving the gripper, physics trials move **gravity**: in the gripper's frame an
accelerating, lifting or shaking gripper is equivalent to a time-varying gravity vector
acting on everything it carries (the equivalence principle; rotational shaking is not
modelled).  That needs no arm, no weld and no mocap dynamics, so a trial costs only a few
hundred steps of a model with a dozen geoms.
"""

from __future__ import annotations

import mujoco
import numpy as np

from karl.geometry import invert, make_T, mat_to_quat
from karl.objects.spec import ObjectSpec
from karl.sim.config import RobotConfig, load_camera_config, load_robot_config
from karl.sim.robot import (
    CONTACT_OBJECT,
    CONTACT_ROBOT,
    CONTACT_STATIC,
    FINGER_JOINTS,
    GripperGeometry,
    add_gripper,
)

#: Where the table is parked during physics trials (m, world).
_PARKED = np.array([0.0, 0.0, -50.0])
#: Penetration (m) tolerated before a kinematic check counts as a collision.
COLLISION_TOLERANCE = 5e-4
# Pad contact stiffness, finger drive inertia and finger limit stiffness come from the gripper
# model itself (karl.sim.robot.add_gripper), so verification and the simulator share one physics.


class GripperRig:
    """2F-85 + one object (+ table) compiled once; reused for many grasp checks.

    Args:
        obj: the object (collision parts; a ``visual_only`` mesh part is kept for ray casting).
        timestep: physics step (s).
        robot_cfg: robot config (gripper force limit, speed).
    """

    def __init__(self, obj: ObjectSpec, *, timestep: float = 0.002, robot_cfg: RobotConfig | None = None) -> None:
        self.obj = obj
        self.robot_cfg = robot_cfg or load_robot_config()
        spec = mujoco.MjSpec()
        spec.modelname = "karl_gripper_rig"
        spec.compiler.degree = False
        spec.option.timestep = timestep
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
        spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
        spec.option.impratio = 10.0
        spec.option.gravity = [0.0, 0.0, 0.0]
        world = spec.worldbody
        mount = world.add_body(name="wrist_3_link")  # add_gripper excludes gripper_base vs wrist_3_link
        self.geo: GripperGeometry = add_gripper(
            spec, mount, np.eye(4), self.robot_cfg, load_camera_config(), visual=False
        )
        for ex in list(spec.excludes):  # contact excludes that name arm links absent here
            if spec.body(ex.bodyname1) is None or spec.body(ex.bodyname2) is None:
                spec.delete(ex)
        body = world.add_body(name="object")
        body.add_freejoint(name="object_free")
        coll = [p for p in obj.parts if not p.visual_only]
        n = max(1, len(coll))
        self._has_visual_mesh = False
        for k, part in enumerate(obj.parts):
            g = body.add_geom(name=f"object_{k}", pos=part.pos, quat=part.quat)
            if part.kind == "box":
                g.type, g.size = mujoco.mjtGeom.mjGEOM_BOX, part.size
            elif part.kind == "cylinder":
                g.type, g.size = mujoco.mjtGeom.mjGEOM_CYLINDER, (*part.size, 0)
            elif part.kind == "sphere":
                g.type, g.size = mujoco.mjtGeom.mjGEOM_SPHERE, (*part.size, 0, 0)
            else:
                mesh = spec.add_mesh(name=f"object_mesh_{k}")
                mesh.file = str(part.mesh_file)
                if part.visual_only:
                    mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
                g.type, g.meshname = mujoco.mjtGeom.mjGEOM_MESH, mesh.name
            if part.visual_only:
                g.contype = g.conaffinity = 0
                g.group = 2
                g.density = 0
                g.mass = 0
                self._has_visual_mesh = self._has_visual_mesh or part.kind == "mesh"
            else:
                # same contact parameters as karl.sim.scene
                g.contype = CONTACT_OBJECT
                g.conaffinity = CONTACT_ROBOT | CONTACT_STATIC
                g.group = 1
                g.mass = part.mass if part.mass is not None else obj.mass / n
                g.friction = [1.0, 0.01, 0.001]
                g.condim = 4
        table = world.add_body(name="table", mocap=True, pos=_PARKED)
        tg = table.add_geom(name="table_top", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.6, 0.6, 0.02], pos=[0, 0, -0.02])
        tg.contype = CONTACT_STATIC
        tg.conaffinity = CONTACT_ROBOT
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        m = self.model
        J = mujoco.mjtObj
        self.object_body = mujoco.mj_name2id(m, J.mjOBJ_BODY, "object")
        jid = mujoco.mj_name2id(m, J.mjOBJ_JOINT, "object_free")
        self.obj_qpos = int(m.jnt_qposadr[jid])
        self.obj_dof = int(m.jnt_dofadr[jid])
        self.finger_qpos = np.array(
            [m.jnt_qposadr[mujoco.mj_name2id(m, J.mjOBJ_JOINT, j)] for j in FINGER_JOINTS], int
        )
        finger_jids = [mujoco.mj_name2id(m, J.mjOBJ_JOINT, j) for j in FINGER_JOINTS]
        #: every actuator that drives a finger slide (one coupled servo or one per finger)
        self.actuators = np.array(
            [a for a in range(m.nu) if m.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT
             and m.actuator_trnid[a, 0] in finger_jids], int,
        )
        self.pad_geoms = np.array([mujoco.mj_name2id(m, J.mjOBJ_GEOM, f"pad_{i}") for i in range(2)])
        self.table_geom = mujoco.mj_name2id(m, J.mjOBJ_GEOM, "table_top")
        self.table_mocap = int(m.body_mocapid[mujoco.mj_name2id(m, J.mjOBJ_BODY, "table")])
        gb = m.geom_bodyid
        collide = (m.geom_contype > 0) | (m.geom_conaffinity > 0)
        self.geom_is_object = (gb == self.object_body) & collide
        self.geom_is_gripper = collide & (gb != self.object_body) & (np.arange(m.ngeom) != self.table_geom)
        self.visual_geom = next(
            (g for g in range(m.ngeom) if gb[g] == self.object_body and not collide[g]
             and m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH), -1,
        )
        #: TCP pose in the world (= gripper base) frame.
        self.T_world_tcp = make_T(self.geo.tcp, np.eye(3))
        ax = self.geo.pad_closed[0] - self.geo.pad_open[0]
        self._slide_dir = ax / np.linalg.norm(ax)

    # ---------------------------------------------------------------- geometry helpers

    def slide_for_opening(self, opening: float | np.ndarray) -> np.ndarray:
        """Slide displacement (m, 0 = open) that gives the inner-face ``opening`` (m)."""
        s = (self.geo.max_opening - np.asarray(opening, float)) / (2 * abs(self._slide_dir[0]))
        return np.clip(s, 0.0, self.geo.slide_travel)

    def pad_centre_offset(self, opening: float | np.ndarray) -> np.ndarray:
        """Height (m, along the approach axis) of the pad centres above the TCP at ``opening``."""
        s = self.slide_for_opening(opening)
        return self.geo.pad_open[0, 2] + s * self._slide_dir[2] - self.geo.tcp[2]

    def opening(self) -> float:
        """Current inner-face opening (m) from both slides."""
        return float(self.geo.opening(self.data.qpos[self.finger_qpos].mean()))

    def T_world_obj(self, T_obj_grasp: np.ndarray) -> np.ndarray:
        """Object pose (world = gripper base frame) that puts the TCP at grasp ``T_obj_grasp``."""
        return self.T_world_tcp @ invert(T_obj_grasp)

    # ---------------------------------------------------------------- state

    def set_state(self, T_world_obj: np.ndarray, slide: float = 0.0, T_world_table: np.ndarray | None = None) -> None:
        """Reset to rest: object at ``T_world_obj``, both fingers at ``slide``, table placed or parked."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[self.obj_qpos:self.obj_qpos + 3] = T_world_obj[:3, 3]
        d.qpos[self.obj_qpos + 3:self.obj_qpos + 7] = mat_to_quat(T_world_obj[:3, :3])
        d.qpos[self.finger_qpos] = slide
        d.ctrl[self.actuators] = slide
        if T_world_table is None:
            d.mocap_pos[self.table_mocap] = _PARKED
            d.mocap_quat[self.table_mocap] = [1, 0, 0, 0]
        else:
            d.mocap_pos[self.table_mocap] = T_world_table[:3, 3]
            d.mocap_quat[self.table_mocap] = mat_to_quat(T_world_table[:3, :3])

    def object_pose(self) -> np.ndarray:
        """Current object pose (4, 4) in the world (= gripper base) frame."""
        d = self.data
        return make_T(d.qpos[self.obj_qpos:self.obj_qpos + 3].copy(), d.qpos[self.obj_qpos + 3:self.obj_qpos + 7].copy())

    def contacts(self) -> tuple[np.ndarray, np.ndarray]:
        """Geom pairs (C, 2) and distances (C,) of the current contacts."""
        n = self.data.ncon
        if n == 0:
            return np.zeros((0, 2), int), np.zeros(0)
        c = self.data.contact
        return np.asarray(c.geom[:n]).copy(), np.asarray(c.dist[:n]).copy()

    def pad_contacts(self) -> np.ndarray:
        """(2,) whether each pad touches the object."""
        pairs, _ = self.contacts()
        out = np.zeros(2, bool)
        if len(pairs) == 0:
            return out
        obj = self.geom_is_object[pairs]
        for i, pad in enumerate(self.pad_geoms):
            out[i] = bool(np.any(((pairs[:, 0] == pad) & obj[:, 1]) | ((pairs[:, 1] == pad) & obj[:, 0])))
        return out

    def in_collision(self, tolerance: float = COLLISION_TOLERANCE) -> bool:
        """Whether the gripper penetrates the object or the table (after :meth:`set_state`)."""
        mujoco.mj_fwdPosition(self.model, self.data)
        pairs, dist = self.contacts()
        if len(pairs) == 0:
            return False
        g_grip = self.geom_is_gripper[pairs]
        g_other = self.geom_is_object[pairs] | (pairs == self.table_geom)
        bad = ((g_grip[:, 0] & g_other[:, 1]) | (g_grip[:, 1] & g_other[:, 0])) & (dist < -tolerance)
        return bool(np.any(bad))

    def grasp_collides(
        self,
        T_obj_grasp: np.ndarray,
        *,
        approach_offsets: tuple[float, ...] = (0.0, 0.02, 0.05, 0.1),
        table: bool = True,
        slide: float = 0.0,
    ) -> bool:
        """Kinematic check of the open gripper at the grasp and backed off along its approach.

        With ``table``, the object stands upright on a table (top = object z ``-rest_height``).
        """
        T_wo = self.T_world_obj(T_obj_grasp)
        T_wt = T_wo @ make_T(np.array([0.0, 0.0, -self.obj.rest_height]), np.eye(3)) if table else None
        for off in approach_offsets:
            shift = make_T(np.array([0.0, 0.0, off]), np.eye(3))  # gripper backs off = world moves +z
            self.set_state(shift @ T_wo, slide, None if T_wt is None else shift @ T_wt)
            if self.in_collision():
                return True
        return False
