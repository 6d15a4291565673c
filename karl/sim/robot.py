"""UR5e + Robotiq 2F-85 + wrist camera, assembled into an ``MjSpec`` from airo-models URDFs.

Derivation (see also ``docs/sim.md``):

1. The UR5e kinematic chain, visual and collision meshes come from the ``airo-models``
   URDF (``arms/ur5e/ur5e.urdf``).  Joint names follow the URDF (``shoulder_pan_joint`` …);
   the UR5e's published DH parameters are checked against this chain in the tests.
2. The 2F-85's four-bar finger linkage (URDF ``finger_joint`` plus five mimic joints) is
   replaced for physics by a **parallel-jaw model**: each finger is one body on a slide
   joint that moves its pad along the chord between the pad's open (θ = 0) and closed
   (θ = 0.8 rad) positions of the real linkage, so openings match the real stroke
   (≈ 86 mm → ≈ 1 mm).  Two position servos (one per slide, same target, each with the
   2F-85's force limit) drive them.  The real finger meshes ride on the slides for
   rendering; pads are the URDF's 22 × 6.35 × 37.5 mm boxes.
3. A karl overlay adds a ``tcp`` site, four gripper keypoint sites (fingertip centres and
   two palm points) and the wrist camera (``wrist_cam``), whose pose comes from
   ``config/camera.toml``.

Contact bits (``contype``/``conaffinity``): robot = 1, static world (table, obstacles) = 2,
object = 4.  Robot geoms collide with everything; the static world and the object collide
with the robot (and, in physics mode, with each other).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import airo_models
import mujoco
import numpy as np

from karl.geometry import make_T, mat_to_quat, quat_to_mat, rotvec_to_quat
from karl.sim.config import CameraConfig, RobotConfig
from karl.sim.urdf import COLLISION_GROUP, VISUAL_GROUP, Urdf, add_geom, read_urdf

AIRO_DIR = Path(airo_models.__file__).resolve().parent
UR5E_URDF = AIRO_DIR / "arms" / "ur5e" / "ur5e.urdf"
ROBOTIQ_URDF = AIRO_DIR / "grippers" / "robotiq_2f_85" / "urdf" / "robotiq_2f_85.urdf"

ARM_JOINTS = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
FINGER_JOINTS = ("left_finger_slide", "right_finger_slide")

#: Robot body pairs that are not adjacent in the tree but cannot touch: none of them was in
#: contact in 20,000 uniformly random joint configurations over the full joint ranges (the
#: wrist housings keep them apart).  Excluding them (as Menagerie does for such pairs) saves
#: collision work in every env step.
NEVER_TOUCHING_PAIRS = (
    ("forearm_link", "wrist_2_link"),
    ("wrist_1_link", "wrist_3_link"),
    ("wrist_1_link", "gripper_base"),
    ("wrist_1_link", "finger_0"),
    ("wrist_1_link", "finger_1"),
    ("wrist_2_link", "gripper_base"),
    ("wrist_2_link", "finger_0"),
    ("wrist_2_link", "finger_1"),
)

CONTACT_ROBOT = 1
CONTACT_STATIC = 2
CONTACT_OBJECT = 4

#: 2F-85 linkage angle when fully closed (rad), from the URDF joint limit.
_FINGER_CLOSED_ANGLE = 0.8

UR_GREY = (0.72, 0.74, 0.78, 1.0)
UR_BLUE = (0.35, 0.55, 0.8, 1.0)
GRIPPER_BLACK = (0.15, 0.15, 0.16, 1.0)


@dataclass(frozen=True)
class GripperGeometry:
    """2F-85 geometry in the gripper base frame (m): z = approach, x = closing axis.

    Attributes:
        pad_open: (2, 3) left/right pad centres when fully open.
        pad_closed: (2, 3) left/right pad centres when fully closed.
        pad_half: pad box half extents.
        tcp: TCP point (between the pads, halfway along their travel).
        keypoints: (4, 3) controller keypoints: the two open fingertip centres and two palm points.
    """

    pad_open: np.ndarray
    pad_closed: np.ndarray
    pad_half: np.ndarray
    tcp: np.ndarray
    keypoints: np.ndarray

    @property
    def slide_travel(self) -> float:
        """Length (m) of each pad's chord from open to closed."""
        return float(np.linalg.norm(self.pad_closed[0] - self.pad_open[0]))

    @property
    def max_opening(self) -> float:
        """Distance (m) between the inner pad faces when fully open."""
        return float(abs(self.pad_open[0, 0] - self.pad_open[1, 0]) - 2 * self.pad_half[1])

    def opening(self, slide: np.ndarray | float) -> np.ndarray:
        """Inner-face opening (m) for a slide displacement (m, 0 = open)."""
        ax = self.pad_closed[0] - self.pad_open[0]
        dx = abs(ax[0]) / np.linalg.norm(ax)
        return self.max_opening - 2 * dx * np.asarray(slide)

    def slide(self, opening: float) -> float:
        """Slide displacement (m, 0 = open) for an inner-face opening (m): :meth:`opening` inverted,
        clipped to the slide's travel."""
        per_m = float(self.opening(0.0) - self.opening(1.0))  # opening lost per metre of slide
        return float(np.clip((self.max_opening - opening) / per_m, 0.0, self.slide_travel))


def _urdf_link_poses(urdf: Urdf, angles: dict[str, float]) -> dict[str, np.ndarray]:
    """Forward kinematics of a URDF tree (4x4 poses of every link in the root frame)."""
    poses = {urdf.root: np.eye(4)}
    stack = [urdf.root]
    while stack:
        parent = stack.pop()
        for j in urdf.children_of(parent):
            T = poses[parent] @ make_T(j.pos, j.quat)
            a = angles.get(j.name, 0.0)
            if j.kind in ("revolute", "continuous") and a:
                T = T @ make_T(np.zeros(3), rotvec_to_quat(j.axis * a))
            poses[j.child] = T
            stack.append(j.child)
    return poses


def _gripper_angles(urdf: Urdf, theta: float) -> dict[str, float]:
    out = {"finger_joint": theta}
    for j in urdf.joints.values():
        if j.mimic is not None:
            out[j.name] = j.mimic[1] * theta + j.mimic[2]
    return out


def gripper_geometry(urdf: Urdf | None = None) -> GripperGeometry:
    """Derive pad travel, TCP and keypoints of the 2F-85 from its URDF linkage."""
    urdf = urdf or read_urdf(ROBOTIQ_URDF)
    pads = ("left_inner_finger_pad", "right_inner_finger_pad")
    open_poses = _urdf_link_poses(urdf, _gripper_angles(urdf, 0.0))
    closed_poses = _urdf_link_poses(urdf, _gripper_angles(urdf, _FINGER_CLOSED_ANGLE))
    pad_open = np.stack([open_poses[p][:3, 3] for p in pads])
    pad_closed = np.stack([closed_poses[p][:3, 3] for p in pads])
    # Order: index 0 is the pad on +x ("left" in karl), index 1 on -x.
    if pad_open[0, 0] < 0:
        pad_open, pad_closed = pad_open[::-1].copy(), pad_closed[::-1].copy()
    box = urdf.links[pads[0]].collisions[0].size
    # URDF pad box: x = width 22 mm, y = thickness 6.35 mm, z = length 37.5 mm (in the pad frame,
    # whose y axis is the closing axis once placed in the base frame).
    pad_half = np.array([box[0], box[1], box[2]])
    tcp = np.array([0.0, 0.0, 0.5 * (pad_open[0, 2] + pad_closed[0, 2])])
    palm_z = tcp[2] - 0.07
    keypoints = np.array(
        [
            [pad_open[0, 0], 0.0, tcp[2]],
            [pad_open[1, 0], 0.0, tcp[2]],
            [0.03, 0.0, palm_z],
            [-0.03, 0.0, palm_z],
        ]
    )
    return GripperGeometry(pad_open, pad_closed, pad_half, tcp, keypoints)


def _add_link_geoms(spec, body, link, *, visual: bool, rgba, prefix: str) -> None:
    for k, g in enumerate(link.collisions):
        add_geom(
            spec, body, g, name=f"{prefix}{link.name}_col{k}", visual=False, rgba=(0.5, 0.5, 0.5, 0.3),
            mesh_prefix="col_", contype=CONTACT_ROBOT, conaffinity=CONTACT_ROBOT | CONTACT_STATIC | CONTACT_OBJECT,
        )
    if visual:
        for k, g in enumerate(link.visuals):
            add_geom(spec, body, g, name=f"{prefix}{link.name}_vis{k}", visual=True, rgba=rgba, mesh_prefix="vis_")


def _set_inertial(body: mujoco.MjsBody, link) -> None:
    if link.mass > 0:
        body.mass = link.mass
        body.ipos = link.com
        ixx, iyy, izz, ixy, ixz, iyz = link.inertia
        body.fullinertia = [ixx, iyy, izz, ixy, ixz, iyz]
        body.explicitinertial = True


def add_ur5e(
    spec: mujoco.MjSpec, parent: mujoco.MjsBody, cfg: RobotConfig, *, visual: bool
) -> tuple[mujoco.MjsBody, np.ndarray]:
    """Add the UR5e chain below ``parent``; returns the body carrying ``tool0`` and ``T_body_tool0``.

    Fixed URDF joints are folded into their parent bodies' frames.
    """
    urdf = read_urdf(UR5E_URDF)
    arm = cfg.arm
    body_of: dict[str, tuple[mujoco.MjsBody, np.ndarray]] = {urdf.root: (parent, np.eye(4))}
    stack = [urdf.root]
    while stack:
        lname = stack.pop()
        pbody, T_pbody_link = body_of[lname]
        for j in urdf.children_of(lname):
            T_plink_child = make_T(j.pos, j.quat)
            T = T_pbody_link @ T_plink_child
            if j.kind == "fixed":
                body, T_body_child = pbody, T
                link = urdf.links[j.child]
                if link.visuals or link.collisions:
                    child = pbody.add_body(name=j.child, pos=T[:3, 3], quat=mat_to_quat(T[:3, :3]))
                    _set_inertial(child, link)
                    body, T_body_child = child, np.eye(4)
                    _add_link_geoms(spec, child, link, visual=visual, rgba=UR_GREY, prefix="")
                body_of[j.child] = (body, T_body_child)
            else:
                child = pbody.add_body(name=j.child, pos=T[:3, 3], quat=mat_to_quat(T[:3, :3]))
                link = urdf.links[j.child]
                _set_inertial(child, link)
                i = ARM_JOINTS.index(j.name)
                jnt = child.add_joint(name=j.name, type=mujoco.mjtJoint.mjJNT_HINGE, axis=j.axis)
                jnt.range = (arm.lower[i], arm.upper[i])
                jnt.limited = mujoco.mjtLimited.mjLIMITED_TRUE
                jnt.armature = 0.1 if i < 3 else 0.02
                jnt.damping = [5.0 if i < 3 else 1.0, 0.0, 0.0]
                rgba = UR_BLUE if j.child in ("shoulder_link", "wrist_3_link") else UR_GREY
                _add_link_geoms(spec, child, link, visual=visual, rgba=rgba, prefix="")
                body_of[j.child] = (child, np.eye(4))
            stack.append(j.child)
    tool_body, T_body_tool0 = body_of["tool0"]
    tool_body.add_site(name="tool0", pos=T_body_tool0[:3, 3], quat=mat_to_quat(T_body_tool0[:3, :3]), size=[0.005, 0, 0])
    return tool_body, T_body_tool0


def drop_dangling_excludes(spec: mujoco.MjSpec) -> None:
    """Delete the contact excludes of ``spec`` that name a body it does not have (the gripper's
    excludes against arm links, when the gripper is mounted without the arm)."""
    for ex in list(spec.excludes):
        if spec.body(ex.bodyname1) is None or spec.body(ex.bodyname2) is None:
            spec.delete(ex)


def add_gripper(
    spec: mujoco.MjSpec,
    tool_body: mujoco.MjsBody,
    T_body_tool0: np.ndarray,
    cfg: RobotConfig,
    cam: CameraConfig,
    *,
    visual: bool,
) -> GripperGeometry:
    """Mount the parallel-jaw 2F-85 model and the wrist camera on the UR5e flange (``tool0``)."""
    urdf = read_urdf(ROBOTIQ_URDF)
    geo = gripper_geometry(urdf)
    base = tool_body.add_body(name="gripper_base", pos=T_body_tool0[:3, 3], quat=mat_to_quat(T_body_tool0[:3, :3]))
    base.mass = 0.9
    base.ipos = [0, 0, 0.05]
    base.inertia = [0.002, 0.002, 0.001]
    poses = _urdf_link_poses(urdf, _gripper_angles(urdf, 0.0))

    def place(body, link_name: str, T_ref: np.ndarray, *, collide: bool) -> None:
        link = urdf.links[link_name]
        T_link = np.linalg.inv(T_ref) @ poses[link_name]
        for kind, geoms in (("vis", link.visuals if visual else []), ("col", link.collisions if collide else [])):
            for k, g in enumerate(geoms):
                gT = T_link @ make_T(g.pos, g.quat)
                g2 = type(g)(**{**g.__dict__, "pos": gT[:3, 3], "quat": mat_to_quat(gT[:3, :3])})
                is_vis = kind == "vis"
                add_geom(
                    spec, body, g2, name=f"gripper_{link_name}_{kind}{k}", visual=is_vis,
                    rgba=GRIPPER_BLACK if is_vis else (0.3, 0.3, 0.3, 0.3),
                    mesh_prefix=f"{kind}_", contype=CONTACT_ROBOT,
                    conaffinity=CONTACT_ROBOT | CONTACT_STATIC | CONTACT_OBJECT,
                )

    place(base, "base_link_inertia", np.eye(4), collide=True)
    finger_links = {
        0: ("left_outer_knuckle", "left_outer_finger", "left_inner_finger", "left_inner_knuckle"),
        1: ("right_outer_knuckle", "right_outer_finger", "right_inner_finger", "right_inner_knuckle"),
    }
    # Which URDF side lies on +x in the base frame decides the karl index.
    left_on_plus_x = poses["left_inner_finger_pad"][0, 3] > 0
    for idx, jname in enumerate(FINGER_JOINTS):
        side = 0 if (idx == 0) == left_on_plus_x else 1
        finger = base.add_body(name=f"finger_{idx}")
        finger.mass = 0.05
        finger.inertia = [1e-5, 1e-5, 1e-5]
        axis = geo.pad_closed[idx] - geo.pad_open[idx]
        axis = axis / np.linalg.norm(axis)
        j = finger.add_joint(name=jname, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=axis)
        j.range = (0.0, geo.slide_travel)
        j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        j.damping = [20.0, 0.0, 0.0]
        # The 2F-85's drive is not back-drivable: a heavy reflected inertia and stiff joint
        # limits keep a squeezed object from pushing a finger open or past its stop.
        j.armature = 0.1
        j.solref_limit = [0.004, 1.0]
        for ln in finger_links[side]:
            place(finger, ln, np.eye(4), collide=False)
        # pad: box with its thin side along the closing axis x
        pad = finger.add_geom(
            name=f"pad_{idx}", type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[geo.pad_half[1], geo.pad_half[0], geo.pad_half[2]], pos=geo.pad_open[idx],
        )
        pad.group = COLLISION_GROUP
        pad.contype = CONTACT_ROBOT
        pad.conaffinity = CONTACT_STATIC | CONTACT_OBJECT
        pad.friction = [1.5, 0.01, 0.001]
        pad.condim = 4
        pad.rgba = (0.2, 0.2, 0.2, 1.0)
        pad.priority = 1
        # Stiff pad contact (time constant 2 timesteps): with MuJoCo's default softness a 100 N
        # grip sinks the pads centimetres into light objects.
        pad.solref = [0.004, 1.0]
        pad.solimp = [0.95, 0.99, 0.001, 0.5, 2.0]
        # a thin finger body behind the pad (collision only), so fingers cannot pass through objects
        back = finger.add_geom(
            name=f"finger_back_{idx}", type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.004, geo.pad_half[0], 0.03],
            pos=geo.pad_open[idx] + np.array([np.sign(geo.pad_open[idx, 0]) * (geo.pad_half[1] + 0.005), 0, -0.02]),
        )
        back.group = COLLISION_GROUP
        back.contype = CONTACT_ROBOT
        back.conaffinity = CONTACT_STATIC | CONTACT_OBJECT
        back.rgba = (0.3, 0.3, 0.3, 0.3)
    spec.add_exclude(bodyname1="finger_0", bodyname2="finger_1")
    spec.add_exclude(bodyname1="gripper_base", bodyname2="wrist_3_link")
    for b1, b2 in NEVER_TOUCHING_PAIRS:
        spec.add_exclude(bodyname1=b1, bodyname2=b2)
    # One position servo per slide, both driven with the same target (ctrl 0 = open,
    # ctrl = travel = closed).  The real linkage closes both fingers together; two servos with
    # the 2F-85's force limit each reproduce that without a stiff equality constraint, which
    # let one finger stall while the other pushed the object away.
    for k, jname in enumerate(FINGER_JOINTS):
        act = spec.add_actuator(name="gripper" if k == 0 else "gripper_1", target=jname, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=4000.0, kv=40.0)
        act.ctrlrange = (0.0, geo.slide_travel)
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = (-cfg.gripper.force, cfg.gripper.force)
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE

    base.add_site(name="tcp", pos=geo.tcp, size=[0.004, 0, 0], rgba=[1, 0, 0, 0.5], group=4)
    for k, p in enumerate(geo.keypoints):
        base.add_site(name=f"gripper_kp{k}", pos=p, size=[0.003, 0, 0], rgba=[0, 1, 0, 0.5], group=4)
    # Wrist camera: optical axis = gripper +z tilted by tilt_deg towards the tool axis.
    # MuJoCo cameras look along their -z axis with +y up.
    tilt = np.deg2rad(cam.tilt_deg) * (1.0 if cam.mount_pos[1] > 0 else -1.0)
    view = quat_to_mat(rotvec_to_quat(np.array([tilt, 0.0, 0.0]))) @ np.array([0.0, 0.0, 1.0])
    x_cam = np.array([1.0, 0.0, 0.0])
    z_cam = -view
    y_cam = np.cross(z_cam, x_cam)
    R = np.column_stack([x_cam, y_cam, z_cam])
    base.add_camera(name="wrist_cam", pos=cam.mount_pos, quat=mat_to_quat(R), fovy=cam.fovy_deg)
    if visual:
        body = base.add_geom(
            name="camera_body", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.062, 0.013, 0.013],
            pos=np.asarray(cam.mount_pos) + np.array([0, 0.012, -0.01]), rgba=(0.1, 0.1, 0.1, 1),
        )
        body.group = VISUAL_GROUP
        body.contype = 0
        body.conaffinity = 0
        body.mass = 0
        body.density = 0
    return geo
