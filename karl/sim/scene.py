"""Scene assembly: table, optional obstacles, the robot and one target object, in code.

:func:`build_scene` is the one entry point.  It returns a compiled ``MjModel`` plus a
:class:`SceneInfo` holding the ids the simulator needs, so no other module looks names up.

Two model variants share one builder:

* ``mode="kinematic"``: visuals optional, object–table contacts disabled (the object is
  carried by its motion generator), used for training and batched evaluation.
* ``mode="physics"``: all contacts on, gravity, actuators; used for grasp closure/lift.

Two robot mounts (``mount``):

* ``"arm"``: the UR5e on ``robot_base`` (at ``robot.toml arm.base_pos``) with the gripper on its
  flange, and the arm's joint position servos (which physics mode drives);
* ``"hand"``: the gripper alone, its base body ``gripper_base`` a direct child of the world at the
  origin (its frame is the flange frame ``tool0``), for a caller that moves it (the hand world of
  :mod:`karl.sim.grasp_physics`).  No arm links, arm joints or arm actuators.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np

from karl.errors import UnknownNameError
from karl.objects.spec import ObjectSpec
from karl.sim.config import CameraConfig, RobotConfig, SceneConfig, load_camera_config, load_robot_config
from karl.sim.robot import (
    ARM_JOINTS,
    CONTACT_OBJECT,
    CONTACT_ROBOT,
    CONTACT_STATIC,
    FINGER_JOINTS,
    GripperGeometry,
    add_gripper,
    add_ur5e,
    drop_dangling_excludes,
)
from karl.sim.urdf import VISUAL_GROUP, set_primitive

MODES = ("kinematic", "physics")
#: What carries the gripper (see the module docstring).
MOUNTS = ("arm", "hand")

#: Table top thickness (m); the top surface is the plane z = 0.
TABLE_THICKNESS = 0.04


@dataclass
class SceneInfo:
    """Ids and geometry of a compiled scene (all frames world unless stated)."""

    mode: str
    arm_qpos_adr: np.ndarray  # (6,) qpos addresses of the UR5e joints ((0,) with the hand mount)
    arm_dof_adr: np.ndarray  # (6,) dof addresses ((0,) with the hand mount)
    finger_qpos_adr: np.ndarray  # (2,) slide joints (0 = open)
    object_qpos_adr: int  # start of the object's free joint (pos 3 + quat 4)
    object_dof_adr: int
    object_body: int
    tcp_site: int
    keypoint_sites: np.ndarray  # (4,)
    camera: int
    gripper_actuator: int  # first finger servo (see gripper_actuators)
    gripper_actuators: np.ndarray  # (2,) both finger servos; drive them with the same ctrl
    gripper: GripperGeometry
    object: ObjectSpec
    robot_geoms: np.ndarray  # geom ids of the robot (collision)
    pad_geoms: np.ndarray  # geom ids of the two finger pads
    object_geoms: np.ndarray
    static_geoms: np.ndarray  # table + obstacles
    obstacle_geoms: np.ndarray
    home_qpos: np.ndarray = field(repr=False, default=None)  # (nq,) robot at home, object at qpos0
    geom_is_robot: np.ndarray = field(repr=False, default=None)  # (ngeom,) bool
    geom_is_pad: np.ndarray = field(repr=False, default=None)  # finger geoms (pads + finger backs)
    geom_is_object: np.ndarray = field(repr=False, default=None)


def _static_box(body: mujoco.MjsBody, name: str, size, pos, rgba, conaffinity: int) -> None:
    g = body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=size, pos=pos, rgba=rgba)
    g.contype = CONTACT_STATIC
    g.conaffinity = conaffinity
    g.group = 0


def _add_lookat_camera(world: mujoco.MjsBody, name: str, eye: np.ndarray, target: np.ndarray, fovy: float) -> None:
    """A fixed camera at ``eye`` (world, m) looking at ``target`` with world z up."""
    fwd = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(fwd, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(x, fwd)
    world.add_camera(name=name, pos=eye, xyaxes=[*x, *y], fovy=fovy)


def _add_obstacles(world: mujoco.MjsBody, conaffinity: int) -> None:
    """The "complex scene" of KARL §V-F: a shelf behind the workspace and a wall at one side."""
    wood = (0.55, 0.4, 0.25, 1.0)
    # shelf: two uprights and two planks, behind the workspace (x ≈ 0.9 m)
    for k, y in enumerate((-0.35, 0.35)):
        _static_box(world, f"shelf_upright_{k}", [0.12, 0.015, 0.35], [0.92, y, 0.35], wood, conaffinity)
    for k, z in enumerate((0.3, 0.6)):
        _static_box(world, f"shelf_plank_{k}", [0.12, 0.35, 0.012], [0.92, 0.0, z], wood, conaffinity)
    # wall on the +y side of the enlarged workspace
    _static_box(world, "wall", [0.3, 0.02, 0.35], [0.55, 0.5, 0.35], (0.8, 0.8, 0.75, 1.0), conaffinity)


def _add_object(spec: mujoco.MjSpec, world: mujoco.MjsBody, obj: ObjectSpec, *, physics: bool, visual: bool) -> None:
    body = world.add_body(name="object", pos=[0.55, 0.0, obj.rest_height])
    body.add_freejoint(name="object_free")
    n_parts = max(1, sum(not p.visual_only for p in obj.parts))
    for k, part in enumerate(obj.parts):
        if part.visual_only and not visual:
            continue
        g = body.add_geom(name=f"object_{k}", pos=part.pos, quat=part.quat, rgba=obj.rgba)
        if part.kind == "mesh":
            mname = f"object_mesh_{k}"
            mesh = spec.add_mesh(name=mname)
            mesh.file = str(part.mesh_file)
            g.type = mujoco.mjtGeom.mjGEOM_MESH
            g.meshname = mname
        else:
            set_primitive(g, part.kind, part.size)
        if part.visual_only:
            g.contype = 0
            g.conaffinity = 0
            g.group = VISUAL_GROUP
            g.density = 0
            g.mass = 0
        else:
            g.contype = CONTACT_OBJECT
            g.conaffinity = CONTACT_ROBOT | (CONTACT_STATIC if physics else 0)
            g.group = 1
            g.mass = obj.mass / n_parts
            g.friction = [1.0, 0.01, 0.001]
            g.condim = 4


def build_spec(
    obj: ObjectSpec,
    scene: SceneConfig | None = None,
    *,
    mode: str = "kinematic",
    robot_cfg: RobotConfig | None = None,
    camera_cfg: CameraConfig | None = None,
    mount: str = "arm",
) -> tuple[mujoco.MjSpec, GripperGeometry]:
    """Assemble (but do not compile) the scene's ``MjSpec``; ``mount`` is ``"arm"`` or ``"hand"``
    (module docstring)."""
    if mode not in MODES:
        raise UnknownNameError("simulation mode", mode, MODES)
    if mount not in MOUNTS:
        raise UnknownNameError("robot mount", mount, MOUNTS)
    scene = scene or SceneConfig()
    robot_cfg = robot_cfg or load_robot_config()
    camera_cfg = camera_cfg or load_camera_config()
    physics = mode == "physics"
    spec = mujoco.MjSpec()
    spec.modelname = f"karl_{scene.scene}_{mode}"
    spec.compiler.degree = False
    spec.option.timestep = 0.002
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0
    if not physics:
        spec.option.gravity = [0, 0, 0]
    spec.visual.global_.offwidth = 1280
    spec.visual.global_.offheight = 960
    spec.visual.quality.shadowsize = 0
    spec.visual.map.znear = 0.01
    world = spec.worldbody
    static_aff = CONTACT_ROBOT | (CONTACT_OBJECT if physics else 0)
    tw, td = scene.table_size
    _static_box(world, "table", [tw / 2, td / 2, TABLE_THICKNESS / 2], [0.35, 0.0, -TABLE_THICKNESS / 2],
                (0.62, 0.6, 0.57, 1.0), static_aff)
    floor = world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3, 3, 0.1], pos=[0, 0, -0.75],
                           rgba=(0.3, 0.32, 0.35, 1))
    floor.contype = 0
    floor.conaffinity = 0
    light = world.add_light(name="top", pos=[0.5, 0.0, 2.0], dir=[0, 0, -1])
    light.castshadow = False
    light.diffuse = [0.8, 0.8, 0.8]
    light2 = world.add_light(name="side", pos=[-0.5, -1.0, 1.5], dir=[0.4, 0.6, -0.6])
    light2.castshadow = False
    light2.diffuse = [0.4, 0.4, 0.4]
    _add_lookat_camera(world, "overview", eye=np.array([1.1, -1.25, 0.9]), target=np.array([0.45, 0.0, 0.15]), fovy=50)
    if scene.scene == "complex":
        _add_obstacles(world, static_aff)
    if mount == "arm":
        base = world.add_body(name="robot_base", pos=robot_cfg.arm.base_pos)
        tool_body, T_body_tool0 = add_ur5e(spec, base, robot_cfg, visual=scene.visual)
    else:
        tool_body, T_body_tool0 = world, np.eye(4)
    geo = add_gripper(spec, tool_body, T_body_tool0, robot_cfg, camera_cfg, visual=scene.visual)
    if mount == "hand":
        drop_dangling_excludes(spec)  # the gripper's excludes against arm links
    _add_object(spec, world, obj, physics=physics, visual=scene.visual)
    if mount == "arm":
        _add_arm_servos(spec)
    # The UR5e's joints are gravity-compensated by its controller; emulate with a gravcomp flag.
    for b in spec.bodies:
        if b.name not in ("world", "object"):
            b.gravcomp = 1.0
    return spec, geo


def _add_arm_servos(spec: mujoco.MjSpec) -> None:
    """Arm actuators: joint position servos whose targets the caller moves at the commanded joint
    speeds (the UR5e controller's servoj).  Position servos stay stiff under load; velocity servos
    with implicit damping sagged once their torque saturated."""
    for j in ARM_JOINTS:
        a = spec.add_actuator(name=f"{j}_pos", target=j, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        a.set_to_position(kp=5000.0 if j in ARM_JOINTS[:3] else 1000.0, kv=200.0 if j in ARM_JOINTS[:3] else 40.0)
        a.forcerange = (-150.0, 150.0) if j in ARM_JOINTS[:3] else (-28.0, 28.0)
        a.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE


def build_scene(
    obj: ObjectSpec,
    scene: SceneConfig | None = None,
    *,
    mode: str = "kinematic",
    robot_cfg: RobotConfig | None = None,
    camera_cfg: CameraConfig | None = None,
    decorate: Callable[[mujoco.MjSpec], None] | None = None,
    mount: str = "arm",
) -> tuple[mujoco.MjModel, SceneInfo]:
    """Build and compile the eye-on-hand scene.

    Args:
        obj: the target object.
        scene: scene contents (obstacles, visuals).
        mode: ``"kinematic"`` (training) or ``"physics"`` (closure and lift).
        decorate: called with the assembled spec before it is compiled, to add static, non-colliding
            extras (e.g. the hand-eye calibration board of :mod:`karl.robot.handeye`), or to give the
            hand mount's ``gripper_base`` a joint.
        mount: ``"arm"`` (UR5e + gripper) or ``"hand"`` (the gripper alone; the arm's entries of
            :class:`SceneInfo` are then empty).
    Returns:
        The model and the ids of everything the simulator touches.
    """
    spec, geo = build_spec(obj, scene, mode=mode, robot_cfg=robot_cfg, camera_cfg=camera_cfg, mount=mount)
    if decorate is not None:
        decorate(spec)
    model = spec.compile()
    if mount == "arm" and pan_link_clear_of_static(model):
        # the pan link can never touch the table or an obstacle (see the function): skip the pair's tests
        spec.add_exclude(bodyname1="world", bodyname2=PAN_LINK)
        model = spec.compile()
    robot_cfg = robot_cfg or load_robot_config()
    info = _scene_info(model, geo, obj, mode, "robot_base" if mount == "arm" else "gripper_base")
    # Home configuration.  (model.qpos0 stays untouched: MuJoCo measures hinge angles from it.)
    info.home_qpos = model.qpos0.copy()
    if info.arm_qpos_adr.size:
        info.home_qpos[info.arm_qpos_adr] = robot_cfg.arm.home
    return model, info


#: The UR5e link turned by the base (pan) joint alone: its pose is a rotation about a fixed vertical axis.
PAN_LINK = "shoulder_link"
#: Clearance (m) the pan link's sweep must keep from every static geom for the exclusion to apply.
PAN_CLEARANCE = 0.001


def _geom_points(model: mujoco.MjModel, g: int) -> np.ndarray:
    """Points (k, 3), geom frame, whose convex hull contains geom ``g``: a mesh's vertices, else the
    corners of its bounding box (``geom_aabb``)."""
    if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
        m = model.geom_dataid[g]
        a = model.mesh_vertadr[m]
        return np.array(model.mesh_vert[a: a + model.mesh_vertnum[m]], float)
    c, h = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    return c + signs * h


def pan_link_clear_of_static(model: mujoco.MjModel) -> bool:
    """Whether the pan link (:data:`PAN_LINK`) can touch no static geom (table, obstacles) in any joint
    configuration, so excluding the world–pan-link pair leaves every collision verdict unchanged.

    The link's only freedom is a hinge about a vertical axis on a body welded to the world, so every
    configuration turns its geoms about that axis: they stay inside the cylinder of radius
    ``max horizontal distance from the axis`` between their lowest and highest point.  The pair is clear
    when the box around that cylinder, grown by :data:`PAN_CLEARANCE` and the geoms' margins, meets no
    static geom's world bounding box (checked at ``qpos0``: static geoms do not move).  False whenever a
    premise fails (no such link, another joint, a tilted axis, a moving parent).
    """
    b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, PAN_LINK)
    if b < 0 or model.body_jntnum[b] != 1 or model.body_weldid[model.body_parentid[b]] != 0:
        return False
    j = model.body_jntadr[b]
    if model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
        return False
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    axis, anchor = data.xaxis[j], data.xanchor[j]
    if abs(abs(axis[2]) - 1.0) > 1e-9:
        return False
    pts, margin = [], 0.0
    for g in range(model.body_geomadr[b], model.body_geomadr[b] + model.body_geomnum[b]):
        if not (model.geom_contype[g] or model.geom_conaffinity[g]):
            continue
        R = data.geom_xmat[g].reshape(3, 3)
        pts.append(_geom_points(model, g) @ R.T + data.geom_xpos[g])
        margin = max(margin, float(model.geom_margin[g] + model.geom_gap[g]))
    if not pts:
        return True
    P = np.concatenate(pts)
    r = float(np.max(np.hypot(P[:, 0] - anchor[0], P[:, 1] - anchor[1])))
    grow = PAN_CLEARANCE + margin
    lo = np.array([anchor[0] - r, anchor[1] - r, P[:, 2].min()]) - grow
    hi = np.array([anchor[0] + r, anchor[1] + r, P[:, 2].max()]) + grow
    for g in np.flatnonzero(model.geom_bodyid == 0):
        if not (model.geom_contype[g] or model.geom_conaffinity[g]):
            continue
        if model.geom_type[g] in (mujoco.mjtGeom.mjGEOM_PLANE, mujoco.mjtGeom.mjGEOM_HFIELD):
            return False  # unbounded, or not worth a special case
        Q = _geom_points(model, g) @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g]
        gm = float(model.geom_margin[g] + model.geom_gap[g])
        if np.all(Q.max(axis=0) + gm >= lo) and np.all(Q.min(axis=0) - gm <= hi):
            return False
    return True


def _ids(model: mujoco.MjModel, kind: mujoco.mjtObj, names) -> np.ndarray:
    return np.array([mujoco.mj_name2id(model, kind, n) for n in names], dtype=int)


def _scene_info(model: mujoco.MjModel, geo: GripperGeometry, obj: ObjectSpec, mode: str,
                robot_root: str = "robot_base") -> SceneInfo:
    """Ids of a compiled scene; the robot is the subtree of body ``robot_root`` (no arm joints in it:
    empty arm addresses)."""
    J = mujoco.mjtObj
    arm_j = _ids(model, J.mjOBJ_JOINT, ARM_JOINTS)
    arm_j = arm_j[arm_j >= 0]
    fin_j = _ids(model, J.mjOBJ_JOINT, FINGER_JOINTS)
    obj_j = mujoco.mj_name2id(model, J.mjOBJ_JOINT, "object_free")
    obj_b = mujoco.mj_name2id(model, J.mjOBJ_BODY, "object")
    robot_bodies = set()
    root = mujoco.mj_name2id(model, J.mjOBJ_BODY, robot_root)
    for b in range(model.nbody):
        p = b
        while p > 0:
            if p == root:
                robot_bodies.add(b)
                break
            p = model.body_parentid[p]
    coll = (model.geom_contype > 0) | (model.geom_conaffinity > 0)
    gb = model.geom_bodyid
    is_robot = np.array([gb[g] in robot_bodies for g in range(model.ngeom)]) & coll
    pads = _ids(model, J.mjOBJ_GEOM, ("pad_0", "pad_1"))
    # Finger geoms (pads and the finger bodies behind them) may touch the object: that is
    # grasping, not a collision.  Palm, camera and arm contacts with the object are collisions.
    fingers = _ids(model, J.mjOBJ_GEOM, ("pad_0", "pad_1", "finger_back_0", "finger_back_1"))
    is_pad = np.zeros(model.ngeom, bool)
    is_pad[fingers] = True
    is_obj = (gb == obj_b) & coll
    static = np.where((model.geom_contype == CONTACT_STATIC))[0]
    obstacles = np.array([g for g in static if model.geom(g).name not in ("table",)], dtype=int)
    return SceneInfo(
        mode=mode,
        arm_qpos_adr=model.jnt_qposadr[arm_j].copy(),
        arm_dof_adr=model.jnt_dofadr[arm_j].copy(),
        finger_qpos_adr=model.jnt_qposadr[fin_j].copy(),
        object_qpos_adr=int(model.jnt_qposadr[obj_j]),
        object_dof_adr=int(model.jnt_dofadr[obj_j]),
        object_body=obj_b,
        tcp_site=mujoco.mj_name2id(model, J.mjOBJ_SITE, "tcp"),
        keypoint_sites=_ids(model, J.mjOBJ_SITE, [f"gripper_kp{k}" for k in range(4)]),
        camera=mujoco.mj_name2id(model, J.mjOBJ_CAMERA, "wrist_cam"),
        gripper_actuator=mujoco.mj_name2id(model, J.mjOBJ_ACTUATOR, "gripper"),
        gripper_actuators=_ids(model, J.mjOBJ_ACTUATOR, ("gripper", "gripper_1")),
        gripper=geo,
        object=obj,
        robot_geoms=np.where(is_robot)[0],
        pad_geoms=pads,
        object_geoms=np.where(is_obj)[0],
        static_geoms=static,
        obstacle_geoms=obstacles,
        geom_is_robot=is_robot,
        geom_is_pad=is_pad,
        geom_is_object=is_obj,
    )
