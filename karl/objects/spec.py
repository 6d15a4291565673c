"""The object description the simulator consumes.

:class:`ObjectSpec` is the contract between the object registry (``karl.objects``) and
scene assembly (``karl.sim.scene``): geometry for collision and rendering, mass, the
resting height on the table and a grasp set.  Built-in primitives (box, cylinder,
sphere) are defined here so that the simulator works before any registry exists; they
carry a small analytic grasp set.  A registry object's spec only says where its verified
grasp pool lives (``grasps_file``); :func:`karl.grasping.load_target` loads it into
``T_obj_grasp`` / ``grasp_scores``.

Frames: the object frame ``obj`` has its origin at the object's reference point
(centre of the bounding box for primitives) with z up when the object rests upright.
Grasp poses ``T_obj_grasp`` (G, 4, 4) are poses of the gripper TCP frame (z = approach
direction, x = closing direction) in the object frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from karl.errors import UnknownNameError
from karl.geometry import make_T, rotvec_to_quat


@dataclass(frozen=True)
class GeomPart:
    """One collision/visual part of an object, in the object frame.

    ``kind`` is ``box`` (size = half extents, m), ``cylinder`` (radius, half length),
    ``sphere`` (radius) or ``mesh`` (``mesh_file`` = convex part, metres).
    ``mass`` (kg), when set, is this part's share of the object mass (registry objects
    split it by part volume); ``None`` lets the scene split the mass evenly.
    """

    kind: str
    size: tuple[float, ...] = ()
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    mesh_file: Path | None = None
    visual_only: bool = False
    mass: float | None = None


@dataclass(frozen=True)
class ObjectSpec:
    """Everything the simulator needs about one target object.

    Attributes:
        name: registry name, e.g. ``"coffee cup"``.
        parts: collision parts (convex) plus optional visual-only parts.
        mass: kg.
        rest_height: height (m) of the object-frame origin above the table when upright.
        extent: half extents (m) of the axis-aligned bounding box in the object frame.
        T_obj_grasp: grasp poses (G, 4, 4) of the TCP frame in the object frame; (0, 4, 4) for a
            registry object until its pool is loaded (:func:`karl.grasping.load_target`).
        rgba: display colour.
        keypoints_obj: (K, 3) object keypoints (m, object frame) used for visibility.
        symmetric: "none" | "z" (continuous about z) | "full" (sphere), for pose errors.
        render_mesh: optional full visual mesh file (metres, object frame).
        aliases: other names the registry resolves to this object.
        grasp_scores: (G,) quality of each grasp in ``T_obj_grasp`` (higher is better), if known.
        com: centre of mass (m, object frame).
        inertia: (3, 3) inertia tensor about the centre of mass (kg m², object axes), if known.
        grasps_file: the object's grasp pool file (``grasps.npz``), if it has one; read by
            :mod:`karl.grasping.pool`, never by the registry.
    """

    name: str
    parts: tuple[GeomPart, ...]
    mass: float
    rest_height: float
    extent: tuple[float, float, float]
    T_obj_grasp: np.ndarray
    rgba: tuple[float, float, float, float] = (0.85, 0.3, 0.2, 1.0)
    keypoints_obj: np.ndarray = field(default_factory=lambda: np.zeros((1, 3)))
    symmetric: str = "none"
    render_mesh: Path | None = None
    aliases: tuple[str, ...] = ()
    grasp_scores: np.ndarray | None = None
    com: tuple[float, float, float] = (0.0, 0.0, 0.0)
    inertia: np.ndarray | None = None
    grasps_file: Path | None = None

    @property
    def diameter(self) -> float:
        """Bounding-box diagonal (m), the object size used by ADD-S thresholds."""
        return float(2.0 * np.linalg.norm(self.extent))


def _side_grasps(radius_or_half: float, z_levels: tuple[float, ...], n_yaw: int) -> list[np.ndarray]:
    """Horizontal grasps around the object's z axis, approaching towards its centre.

    The TCP sits on the axis; approach (TCP z) points horizontally inwards and the
    closing direction (TCP x) is horizontal too, so the fingers close across the body.
    """
    out = []
    for z in z_levels:
        for k in range(n_yaw):
            yaw = 2 * np.pi * k / n_yaw
            # approach along -radial direction: start with TCP z = world -x, x = world y.
            R0 = np.column_stack([[0, 1, 0], [0, 0, -1], [-1, 0, 0]]).astype(float)  # columns x, y, z
            qyaw = rotvec_to_quat(np.array([0, 0, yaw]))
            Ryaw = make_T(np.zeros(3), qyaw)[:3, :3]
            out.append(make_T(np.array([0, 0, z]), Ryaw @ R0))
    return out


def _top_grasps(z_top: float, n_yaw: int) -> list[np.ndarray]:
    """Top-down grasps: TCP z points down (world -z), closing axis rotated about z."""
    out = []
    R_down = np.column_stack([[1, 0, 0], [0, -1, 0], [0, 0, -1]]).astype(float)
    for k in range(n_yaw):
        yaw = np.pi * k / n_yaw
        Ryaw = make_T(np.zeros(3), rotvec_to_quat(np.array([0, 0, yaw])))[:3, :3]
        out.append(make_T(np.array([0, 0, z_top]), Ryaw @ R_down))
    return out


def _box_keypoints(hx: float, hy: float, hz: float) -> np.ndarray:
    s = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    return np.vstack([np.zeros((1, 3)), s * [hx, hy, hz]])


def primitive_object(name: str) -> ObjectSpec:
    """Built-in primitive objects: ``box``, ``cylinder``, ``sphere``."""
    if name == "box":
        hx, hy, hz = 0.03, 0.03, 0.05
        grasps = _top_grasps(hz - 0.02, 2) + _side_grasps(hx, (0.0,), 4)
        return ObjectSpec(
            name="box",
            parts=(GeomPart("box", (hx, hy, hz)),),
            mass=0.15,
            rest_height=hz,
            extent=(hx, hy, hz),
            T_obj_grasp=np.stack(grasps),
            rgba=(0.2, 0.5, 0.85, 1.0),
            keypoints_obj=_box_keypoints(hx, hy, hz),
        )
    if name == "cylinder":
        r, h = 0.03, 0.06
        grasps = _top_grasps(h - 0.015, 4) + _side_grasps(r, (0.0, 0.02), 8)
        return ObjectSpec(
            name="cylinder",
            parts=(GeomPart("cylinder", (r, h)),),
            mass=0.2,
            rest_height=h,
            extent=(r, r, h),
            T_obj_grasp=np.stack(grasps),
            rgba=(0.85, 0.3, 0.2, 1.0),
            keypoints_obj=_box_keypoints(r * 0.7, r * 0.7, h),
            symmetric="z",
        )
    if name == "sphere":
        r = 0.03
        grasps = _top_grasps(0.0, 4) + _side_grasps(r, (0.0,), 8)
        return ObjectSpec(
            name="sphere",
            parts=(GeomPart("sphere", (r,)),),
            mass=0.1,
            rest_height=r,
            extent=(r, r, r),
            T_obj_grasp=np.stack(grasps),
            rgba=(0.3, 0.75, 0.3, 1.0),
            keypoints_obj=_box_keypoints(r * 0.6, r * 0.6, r * 0.6),
            symmetric="full",
        )
    raise UnknownNameError("primitive object", name, PRIMITIVES)


PRIMITIVES = ("box", "cylinder", "sphere")
