"""The target's mask from the sensor data alone: no segmentation buffer, no ground truth.

A real RGB-D camera gives depth (and colour), the robot gives its joint state; this module turns
those into the named object's mask, for :class:`~karl.perception.rendered.RenderedPerception`
in place of the renderer's segmentation (:mod:`karl.perception.mask`):

1. **Robot.** The MuJoCo model of the arm and gripper, posed at the joint state, is rendered
   from the camera (:class:`RobotDepthRenderer`); observed pixels at (or behind) the rendered
   robot surface are the robot.  The hand is rigid with the wrist camera, so its render is
   cached per finger state and redone only when another robot link enters the view.
2. **Table.** The plane is fitted by RANSAC among the points near the known table top
   (``z_world = table_height`` from the camera pose; :func:`fit_table_plane`), or taken as known.
   Points less than a noise-scaled clearance above it, or below it (floor, table sides), go.
3. **Clusters.** The remaining pixels are joined with their 8-neighbours unless the depth jumps
   (:func:`depth_clusters`); clusters of at least ``mask.min_pixels`` are the candidates.
4. **The object's cluster.** Each candidate is scored against the named object's model
   (:func:`score_clusters`): its extent must fit inside the model's diameter and should reach the
   model's middle dimension; its colour (when the frame has RGB) should match the object's; and
   once the object was seen, its points must lie in the object's bounding sphere about the
   predicted pose (temporal consistency; while tracking, only that sphere's image is searched).
   A candidate away from the prediction (after ``redetect_frames`` frames without the object),
   or any candidate without one (the first frame), must also be explained by a quick
   registration of the model, its silhouette agreeing with the depth around it: this turns away
   fragments of the shelf and the wall.  Candidates near the prediction are merged (a finger in
   front of the object cuts it in two), and smaller clusters touching the chosen one join it
   while the union still fits the model (a cup's handle, cut off from its body by a depth jump).

:class:`DepthMaskTracker` implements both :class:`~karl.perception.protocols.Detector` and
:class:`~karl.perception.protocols.MaskTracker`.  Frames are in the OpenCV camera convention;
``T_cam_obj`` is the object's pose in the camera frame, ``T_world_cam`` the camera's in the world.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field

import mujoco
import numpy as np

from karl.geometry import transform_points
from karl.objects.spec import ObjectSpec
from karl.perception.camera import RgbdFrame, WristCamera, backproject, valid_depth
from karl.perception.config import MaskConfig, PerceptionConfig, SegmentationConfig, load_perception_config
from karl.perception.icp import dilate
from karl.perception.language import resolve_target
from karl.perception.mask import mask_box
from karl.perception.model_points import model_cloud
from karl.perception.protocols import Detection, MaskResult, Reason
from karl.perception.registration import IcpRegistrar
from karl.sim.config import DepthNoiseConfig, load_camera_config

#: Geom group that no camera shows (MuJoCo has groups 0–5; karl's cameras show 0–2).
_HIDDEN_GROUP = 5
#: The robot's collision geoms (karl scenes) and a group the camera shows.
_COLLISION_GROUP, _SHOWN_GROUP = 3, 2

#: A robot link counts as in view when a mesh vertex projects within this of the image, px.
ARM_VIEW_MARGIN_PX = 8.0

#: A model fit with at least this fraction of the model inside the image saw the whole cluster.
_WHOLE_IN_VIEW = 0.99

#: Corners of the unit cube about the origin (8, 3).
_CUBE = np.array([[x, y, z] for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)])

#: A depth image in metres (H, W) float32, 0 = no return, or None when there is none.
RobotDepth = Callable[[RgbdFrame], "np.ndarray | None"]


# ---------------------------------------------------------------------------------------- robot
def robot_geoms(model: mujoco.MjModel, root_body: str = "robot_base") -> np.ndarray:
    """(ngeom,) bool: the geoms of the robot, every body under ``root_body`` (a world child)."""
    root = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, root_body)
    if root < 0:
        raise ValueError(f"no body {root_body!r} in the model")
    return model.body_rootid[model.geom_bodyid] == root


class RobotDepthRenderer:
    """Depth of the robot alone (its MuJoCo model at the current joint state) from the camera.

    The hand (every body welded to the camera's body, with the fingers under it) moves with the
    camera, so its depth image depends only on the finger joints: it is rendered once per finger
    state and cached.  The rest of the arm is rendered, and its depth combined with the hand's,
    only while one of its links may be in view (:meth:`arm_in_view`); the arm links are drawn with
    their collision meshes where they have one.

    Args:
        camera: the wrist camera (its GL context and MuJoCo model are reused).
        data: the state the robot is rendered in; the caller keeps its joint positions current
            (``mj_kinematics`` done), as the simulator does, or as a real robot's joint state would.
        root_body: the robot's root body.
    """

    def __init__(self, camera: WristCamera, data: mujoco.MjData, root_body: str = "robot_base") -> None:
        model = camera.model
        self.camera, self.data = camera, data
        is_robot = robot_geoms(model, root_body)
        cam_body = int(model.cam_bodyid[camera.camera])
        weld = int(model.body_weldid[cam_body])
        in_hand = np.zeros(model.nbody, bool)
        for b in range(model.nbody):  # the weld body's subtree: the hand and its fingers
            p = b
            while p > 0 and p != weld:
                p = model.body_parentid[p]
            in_hand[b] = p == weld and p > 0
        self._hand_qpos = np.concatenate(
            [
                np.arange(model.jnt_qposadr[j], model.jnt_qposadr[j] + _qpos_width(model.jnt_type[j]))
                for j in range(model.njnt)  # the weld body's own joint moves the camera with it
                if in_hand[model.jnt_bodyid[j]] and model.jnt_bodyid[j] != weld
            ]
            or [np.zeros(0, int)]
        ).astype(int)
        shown = camera.shown_groups[np.clip(model.geom_group, 0, 5)]
        arm = is_robot & ~in_hand[model.geom_bodyid]
        # the whole robot, its arm links drawn with their collision meshes where they have one:
        # ~1–2k faces instead of 9–40k, convex and a little larger than the visual surface (the
        # safe side for removal).  The hand, next to the object, keeps its visual meshes.
        mesh = model.geom_type == mujoco.mjtGeom.mjGEOM_MESH
        coll = arm & mesh & ~shown & (model.geom_group == _COLLISION_GROUP)
        simple = np.isin(model.geom_bodyid, model.geom_bodyid[coll])
        self._model = copy.copy(model)  # same meshes; only the geom groups differ
        self._model.geom_group[~is_robot | (arm & shown & simple)] = _HIDDEN_GROUP
        self._model.geom_group[coll] = _SHOWN_GROUP
        self._arm_geoms = np.flatnonzero(arm & shown)
        self._verts = {  # mesh vertices, geom frame (V, 3), m
            int(g): model.mesh_vert[
                model.mesh_vertadr[model.geom_dataid[g]] : model.mesh_vertadr[model.geom_dataid[g]]
                + model.mesh_vertnum[model.geom_dataid[g]]
            ].astype(float)
            for g in self._arm_geoms
            if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH
        }
        K, w, h = camera.K, camera.width, camera.height
        sides = np.array(  # inward normals of the frustum's four side planes (OpenCV camera frame)
            [
                [K[0, 0], 0.0, K[0, 2]],
                [-K[0, 0], 0.0, w - K[0, 2]],
                [0.0, K[1, 1], K[1, 2]],
                [0.0, -K[1, 1], h - K[1, 2]],
            ]
        )
        self._sides = sides / np.linalg.norm(sides, axis=1, keepdims=True)
        self._hand_model = copy.copy(self._model)
        self._hand_model.geom_group[arm] = _HIDDEN_GROUP
        self._arm_model = copy.copy(self._model)
        self._arm_model.geom_group[is_robot & ~arm] = _HIDDEN_GROUP
        self._cache: dict[bytes, np.ndarray] = {}
        self.renders = 0
        """Render passes done (cache misses and arm-in-view frames)."""

    def arm_in_view(self, T_world_cam: np.ndarray) -> bool:
        """Whether a robot link outside the hand may be visible.

        A link's bounding sphere is first tested against the camera's frustum; a mesh that passes
        is then tested vertex by vertex (any vertex in front of the camera projecting within
        :data:`ARM_VIEW_MARGIN_PX` of the image).  The meshes are fine (triangles of a few mm),
        so a link crossing the view always has vertices in it.
        """
        if len(self._arm_geoms) == 0:
            return False
        T_cam_world = np.linalg.inv(T_world_cam)
        c = transform_points(T_cam_world, self.data.geom_xpos[self._arm_geoms])  # (G, 3) camera frame
        r = self.camera.model.geom_rbound[self._arm_geoms]
        near = (c @ self._sides.T >= -r[:, None]).all(1) & (c[:, 2] > -r)
        K, m = self.camera.K, ARM_VIEW_MARGIN_PX
        for g in self._arm_geoms[near]:
            # the geom's bounding box: wholly outside one side of the frustum → not seen
            R_cam_geom = T_cam_world[:3, :3] @ self.data.geom_xmat[g].reshape(3, 3)
            t_cam_geom = T_cam_world[:3, :3] @ self.data.geom_xpos[g] + T_cam_world[:3, 3]
            box = self.camera.model.geom_aabb[g]
            corners = (box[:3] + _CUBE * box[3:]) @ R_cam_geom.T + t_cam_geom  # (8, 3)
            if (corners @ self._sides.T < 0).all(0).any() or (corners[:, 2] <= 0).all():
                continue
            verts = self._verts.get(int(g))
            if verts is None:  # a primitive: its bounding sphere decides
                return True
            p = verts @ R_cam_geom.T + t_cam_geom
            p = p[p[:, 2] > 1e-3]
            u = K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2]
            v = K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]
            if np.any((u > -m) & (u < self.camera.width + m) & (v > -m) & (v < self.camera.height + m)):
                return True
        return False

    def __call__(self, frame: RgbdFrame) -> np.ndarray:
        """(H, W) float32 depth of the robot alone, m (0 where the robot is not seen)."""
        Twc = frame.T_world_cam if frame.T_world_cam is not None else self.camera.T_world_cam(self.data)
        key = np.round(self.data.qpos[self._hand_qpos], 5).tobytes()
        hand = self._cache.get(key)
        if hand is None:
            if len(self._cache) > 64:
                self._cache.clear()
            self.renders += 1
            hand = self._cache[key] = self.camera.render_depth(self.data, self._hand_model)
        if not self.arm_in_view(np.asarray(Twc, float)):
            return hand
        self.renders += 1
        arm = self.camera.render_depth(self.data, self._arm_model)
        both = (hand > 0) & (arm > 0)
        return np.where(both, np.minimum(hand, arm), hand + arm)  # the nearer surface; 0 = none


def _qpos_width(jnt_type: int) -> int:
    """qpos entries of a joint of MuJoCo type ``jnt_type``."""
    J = mujoco.mjtJoint
    return {int(J.mjJNT_FREE): 7, int(J.mjJNT_BALL): 4}.get(int(jnt_type), 1)


def robot_pixels(depth: np.ndarray, robot_depth: np.ndarray | None, cfg: SegmentationConfig) -> np.ndarray:
    """(H, W) bool: observed pixels that are the robot.

    A pixel is robot when the rendered robot (``robot_depth``, 0 = none) lies in its
    ``robot_dilate_px`` neighbourhood and the observed depth is not more than
    ``robot_depth_tolerance`` in front of the nearest rendered robot depth there.  Anything
    clearly in front of the robot (an object between the fingers and the camera) is kept.
    """
    if robot_depth is None:
        return np.zeros(depth.shape, bool)
    import cv2

    far = np.float32(1e3)
    r = np.where(robot_depth > 0, robot_depth, far).astype(np.float32)
    if cfg.robot_dilate_px > 0:
        k = np.ones((2 * cfg.robot_dilate_px + 1,) * 2, np.uint8)
        r = cv2.erode(r, k)  # nearest robot depth in the neighbourhood
    return (r < far) & (depth >= r - cfg.robot_depth_tolerance)


# ---------------------------------------------------------------------------------------- table
@dataclass(frozen=True)
class Plane:
    """The table plane in the camera frame: ``height(p) = n · p + d`` (m), ``n`` (3,) unit, pointing
    to the camera's side (so the camera, at the origin, has height ``d`` > 0)."""

    n: np.ndarray
    d: float
    fitted: bool
    """True when RANSAC found it; False when it is the known plane (or there is none)."""
    inliers: int = 0


#: No table found (no camera pose and too little depth to fit one): every point lies above it.
NO_PLANE = Plane(n=np.array([0.0, 0.0, -1.0]), d=float("inf"), fitted=False)


def known_plane(T_world_cam: np.ndarray, table_height: float) -> Plane:
    """The plane ``z_world = table_height`` in the camera frame of ``T_world_cam`` (4, 4)."""
    R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
    n = R.T @ np.array([0.0, 0.0, 1.0])  # world up in camera coordinates
    return Plane(n=n, d=float(t[2] - table_height), fitted=False)


def clearance(z: np.ndarray, noise: DepthNoiseConfig, cfg: SegmentationConfig) -> np.ndarray:
    """Height above the plane (m) below which a point at depth ``z`` (m) counts as table."""
    return np.maximum(cfg.clearance_min, cfg.clearance_sigmas * (noise.base + noise.quad * z * z))


def fit_table_plane(
    P: np.ndarray,
    T_world_cam: np.ndarray | None,
    cfg: SegmentationConfig,
    noise: DepthNoiseConfig,
    rng: np.random.Generator,
) -> Plane:
    """RANSAC plane among camera-frame points ``P`` (N, 3), m.

    With a camera pose, only points within ``plane_window`` of the known table plane are sampled,
    and a fit tilted by more than ``plane_max_tilt_deg`` or offset by more than ``plane_window``
    from it is rejected: a box's top face cannot pass for the table.  Without enough support the
    known plane is returned.  Without a camera pose the best-supported plane of all points is
    taken (:data:`NO_PLANE` when there is none).  The inlier band is :func:`clearance` of each
    point's depth.
    """
    prior = known_plane(T_world_cam, cfg.table_height) if T_world_cam is not None else None
    if cfg.plane == "known":
        if prior is None:
            raise ValueError("segmentation.plane = 'known' needs frames with T_world_cam")
        return prior
    if len(P) > cfg.ransac_points:
        P = P[np.linspace(0, len(P) - 1, cfg.ransac_points).astype(int)]
    if prior is not None:
        P = P[np.abs(P @ prior.n + prior.d) < cfg.plane_window]
    if len(P) < max(3, cfg.plane_min_inliers):
        return prior if prior is not None else NO_PLANE
    band = clearance(P[:, 2], noise, cfg)  # (N,)
    tri = P[rng.integers(0, len(P), (cfg.ransac_iterations, 3))]  # (I, 3, 3)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-9
    n = n[ok] / norm[ok, None]
    a = tri[ok, 0]
    n *= np.where(((-a) * n).sum(1) < 0, -1.0, 1.0)[:, None]  # the camera on the positive side
    d = -(n * a).sum(1)
    if prior is not None:
        keep = n @ prior.n >= np.cos(np.deg2rad(cfg.plane_max_tilt_deg))
        n, d = n[keep], d[keep]
    if len(n) == 0:
        return prior if prior is not None else NO_PLANE
    count = (np.abs(P @ n.T + d) < band[:, None]).sum(0)  # (I,)
    b = int(np.argmax(count))
    inl = P[np.abs(P @ n[b] + d[b]) < band]
    if len(inl) < cfg.plane_min_inliers:
        return prior if prior is not None else Plane(n[b], float(d[b]), True, len(inl))
    c = inl.mean(0)
    nn = np.linalg.svd(inl - c, full_matrices=False)[2][2]  # least-squares normal of the inliers
    nn = nn if nn @ (-c) > 0 else -nn
    fit = Plane(nn, float(-nn @ c), True, len(inl))
    tilted = prior is not None and nn @ prior.n < np.cos(np.deg2rad(cfg.plane_max_tilt_deg))
    if tilted or (prior is not None and abs(prior.n @ c + prior.d) > cfg.plane_window):
        return prior
    return fit


# ---------------------------------------------------------------------------------------- clusters
def depth_clusters(
    depth: np.ndarray, fg: np.ndarray, cfg: SegmentationConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Connected regions of ``fg`` (H, W) bool, cut where the depth (H, W, m) jumps.

    Two 8-neighbours join when their depths differ by less than max(jump_min, jump_rel × z).
    Returns ``labels`` (H, W) int32 (−1: not foreground), numbered largest first, and their pixel
    counts (C,), descending.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    labels = np.full(depth.shape, -1, np.int32)
    n = int(fg.sum())
    if n == 0:
        return labels, np.zeros(0, int)
    rr, cc = np.flatnonzero(fg.any(1)), np.flatnonzero(fg.any(0))
    crop = (slice(rr[0], rr[-1] + 1), slice(cc[0], cc[-1] + 1))  # fg's bounding box
    fg_c = fg[crop]
    Hh, W = fg_c.shape
    idx = np.full((Hh, W), -1, np.int64)
    idx[fg_c] = np.arange(n)
    z = depth[crop].astype(np.float32)
    rows, cols = [], []  # the joined pixel pairs
    for dv, du in ((0, 1), (1, 0), (1, 1), (1, -1)):
        a = (slice(0, Hh - dv), slice(max(0, -du), W - max(0, du)))
        b = (slice(dv, Hh), slice(max(0, du), W - max(0, -du)))
        ia, ib = idx[a], idx[b]
        za, zb = z[a], z[b]
        join = (ia >= 0) & (ib >= 0) & (np.abs(za - zb) < np.maximum(cfg.jump_min, cfg.jump_rel * za))
        rows.append(ia[join])
        cols.append(ib[join])
    r, c = np.concatenate(rows), np.concatenate(cols)
    graph = coo_matrix((np.ones(len(r), np.int8), (r, c)), shape=(n, n))
    _, lab = connected_components(graph, directed=False)
    sizes = np.bincount(lab)
    order = np.argsort(-sizes, kind="stable")
    remap = np.full(len(sizes), -1, np.int32)
    remap[order] = np.arange(len(order), dtype=np.int32)
    lab_c = np.full((Hh, W), -1, np.int32)
    lab_c[fg_c] = remap[lab]
    labels[crop] = lab_c
    return labels, sizes[order]


@dataclass(frozen=True)
class ObjectShape:
    """What the segmenter knows of the named object's model (object frame, m).

    Attributes:
        centre: (3,) centre of the model cloud's bounding box.
        radius: largest distance of a model point from ``centre``.
        diameter: the bounding box's diagonal.
        middle: the middle one of the bounding box's three edge lengths (a view of the object
            usually spans at least this).
        chroma: (3,) the object's colour as chromaticity r, g, b / (r + g + b).
    """

    centre: np.ndarray
    radius: float
    diameter: float
    middle: float
    chroma: np.ndarray

    @staticmethod
    def of(obj: ObjectSpec, n_points: int = 2000, seed: int = 0) -> ObjectShape:
        pts = model_cloud(obj, n_points, seed).points
        lo, hi = pts.min(0), pts.max(0)
        c = (lo + hi) / 2
        rgb = np.asarray(obj.rgba[:3], float)
        return ObjectShape(
            centre=c,
            radius=float(np.linalg.norm(pts - c, axis=1).max()),
            diameter=float(np.linalg.norm(hi - lo)),
            middle=float(np.sort(hi - lo)[1]),
            chroma=rgb / max(rgb.sum(), 1e-9),
        )


@dataclass
class ClusterScore:
    """Score of one cluster (label ``label`` of :func:`depth_clusters`)."""

    label: int
    n_pixels: int
    extent: float
    """Largest extent along the cluster's principal axes, m."""
    size: float
    """min(1, extent / the model's middle dimension)."""
    temporal: float
    """Fraction of its points inside the object's bounding sphere about the prediction (1 without)."""
    colour: float
    """Colour agreement in (0, 1] (1 without RGB)."""
    total: float
    """size × temporal × colour; size × colour × model_fit where the model fit decided."""
    fits: bool
    """Passes the size gate."""
    near: bool = True
    """At least ``min_track_overlap`` of its points lie in that sphere (True without a prediction)."""
    model_fit: float = float("nan")
    """How well a quick registration of the object's model explains the cluster: depth/mask
    consistency² × the part of the fitted model inside the image (0 when ICP's inlier fraction is
    below ``registration.min_score``); detection without a prior only, NaN when not run."""


def score_clusters(
    labels: np.ndarray,
    n_clusters: int,
    P: np.ndarray,
    pix: np.ndarray,
    shape: ObjectShape,
    cfg: SegmentationConfig,
    *,
    rgb: np.ndarray | None = None,
    prior_T_cam_obj: np.ndarray | None = None,
    margin: float = 0.0,
) -> list[ClusterScore]:
    """Score every cluster against the object's model.

    Args:
        labels: (H, W) cluster labels (−1 = none); ``n_clusters`` labels 0..C−1.
        P: (N, 3) camera-frame points of the labelled pixels ``pix`` (N, 2) ``(u, v)``.
        shape: the object's model summary.
        rgb: (H, W, 3) uint8 colour, or None (no colour term).
        prior_T_cam_obj: (4, 4) predicted object pose in this camera frame, or None (no
            temporal gate).
        margin: growth of the object's bounding sphere for the temporal gate, m.
    Returns:
        one :class:`ClusterScore` per cluster.
    """
    lab = labels[pix[:, 1], pix[:, 0]]
    c_pred = None
    if prior_T_cam_obj is not None:
        c_pred = prior_T_cam_obj[:3, :3] @ shape.centre + prior_T_cam_obj[:3, 3]
    out = []
    for k in range(n_clusters):
        Pk = P[lab == k]
        extent = _extent(Pk)
        fits = extent <= (1.0 + cfg.size_tolerance) * shape.diameter
        size = min(1.0, extent / max(shape.middle, 1e-6))
        temporal = 1.0
        if c_pred is not None:
            temporal = float(np.mean(np.linalg.norm(Pk - c_pred, axis=1) <= shape.radius + margin))
        colour = 1.0
        if rgb is not None and cfg.colour_weight > 0:
            px = pix[lab == k]
            col = rgb[px[:, 1], px[:, 0]].astype(float).mean(0)
            dist = np.linalg.norm(col / max(col.sum(), 1e-9) - shape.chroma)
            colour = float(np.exp(-0.5 * (dist / cfg.colour_sigma) ** 2) ** cfg.colour_weight)
        total = size * temporal * colour
        near = temporal >= cfg.min_track_overlap
        out.append(ClusterScore(k, len(Pk), extent, size, temporal, colour, total, bool(fits), bool(near)))
    return out


# ---------------------------------------------------------------------------------------- tracker
@dataclass
class SegmentTiming:
    """Wall time of the stages of one :meth:`DepthMaskTracker.segment` call, ms."""

    robot_ms: float = 0.0
    plane_ms: float = 0.0
    cluster_ms: float = 0.0
    score_ms: float = 0.0


@dataclass
class Segment:
    """Result of :meth:`DepthMaskTracker.segment`.

    Attributes:
        mask: (H, W) bool target mask, or None.
        reason: None with a mask, else a :class:`~karl.perception.protocols.Reason`.
        plane: the table plane used (camera frame).
        scores: every candidate cluster's score (diagnostics).
        chosen: the score of the cluster the mask grew from, None without a mask.
        timing: per-stage wall time.
    """

    mask: np.ndarray | None
    reason: str | None
    plane: Plane | None = None
    scores: list[ClusterScore] = field(default_factory=list)
    chosen: ClusterScore | None = None
    timing: SegmentTiming = field(default_factory=SegmentTiming)


class DepthMaskTracker:
    """Detector and mask tracker on sensor data (see the module docstring).

    Args:
        obj: the target's model; the only object this detector can name.
        robot_depth: robot-alone depth for a frame (a :class:`RobotDepthRenderer`), or None when
            no robot is in view.
        known: names and aliases for the language stage (default: the object's name and aliases).
        cfg: perception config (``[segmentation]`` and ``[mask]``).
        noise: the depth sensor's noise model (default: ``camera.toml [depth_noise]``; its σ(z)
            sets the table clearance even when the simulated noise is off).
        seed: seeds RANSAC (the same frames give the same masks).
    """

    def __init__(
        self,
        obj: ObjectSpec,
        robot_depth: RobotDepth | None = None,
        known: Mapping[str, Iterable[str]] | Iterable[str] | None = None,
        cfg: PerceptionConfig | None = None,
        noise: DepthNoiseConfig | None = None,
        seed: int = 0,
    ) -> None:
        pcfg = cfg or load_perception_config()
        self.cfg: SegmentationConfig = pcfg.segmentation
        self.mask_cfg: MaskConfig = pcfg.mask
        self.obj = obj
        self.shape = ObjectShape.of(obj, pcfg.model.n_points, pcfg.model.seed)
        self.robot_depth = robot_depth
        self.known = known if known is not None else {obj.name: tuple(obj.aliases)}
        self.noise = noise or load_camera_config().depth_noise
        self.rng = np.random.default_rng(seed)
        self.pcfg = pcfg
        self._fit_reg = None  # quick registrar of the model-fit check, built on first use
        self._rejected: list[tuple[np.ndarray, int]] = []  # (world centroid, frame) of failed fits
        self._frame = 0
        self._plane_world: tuple[np.ndarray, float, int] | None = None  # (n_w, e_w, frame) last fit
        self.name: str | None = None
        self.lost_frames = 0
        self.last_box: tuple[int, int, int, int] | None = None
        self.last: Segment | None = None

    # ----------------------------------------------------------------- the segmentation itself
    def segment(self, frame: RgbdFrame, prior_T_cam_obj: np.ndarray | None = None) -> Segment:
        """The target's mask in ``frame`` (no ground truth used).

        ``prior_T_cam_obj`` (4, 4): the predicted pose in this frame's camera frame.  With it, the
        clusters inside the object's bounding sphere about the prediction (grown while the object
        is missed) are the object, merged when an occluder cut it apart; clusters away from it are
        considered only after ``redetect_frames`` frames without a mask, and only when a quick
        registration of the model explains them, as every cluster is without a prediction.
        """
        tm = SegmentTiming()
        self._frame += 1
        depth = np.asarray(frame.depth)
        ok = valid_depth(depth)
        t0 = time.perf_counter()
        rob = robot_pixels(depth, self.robot_depth(frame) if self.robot_depth else None, self.cfg)
        t1 = time.perf_counter()
        tm.robot_ms = (t1 - t0) * 1e3
        if not ok.any():
            return Segment(None, Reason.NO_DEPTH, timing=tm)
        Hh, W = depth.shape
        K = frame.K
        stride = max(1, int(np.sqrt(Hh * W / self.cfg.ransac_points)))  # a grid of ~ransac_points pixels
        grid = np.zeros_like(ok)
        grid[::stride, ::stride] = True
        Twc = None if frame.T_world_cam is None else np.asarray(frame.T_world_cam, float)
        plane = self._table(depth, K, grid & ok & ~rob, Twc)
        c = self.cfg
        margin = min(c.track_margin + c.track_margin_growth * self.lost_frames, c.track_margin_max)
        prior = None if prior_T_cam_obj is None else np.asarray(prior_T_cam_obj, float)
        win: tuple[slice, slice] = (slice(0, Hh), slice(0, W))
        if prior is not None and self.lost_frames < c.redetect_frames:
            # only clusters near the prediction can be chosen: look only at its image
            c_pred = prior[:3, :3] @ self.shape.centre + prior[:3, 3]
            win = sphere_window(c_pred, self.shape.radius + margin, K, (Hh, W))
        d_w, K_w = depth[win], window_intrinsics(K, win)
        # height above the plane of every pixel: h = z (n · ray(u, v)) + d,
        # ray = ((u − cx)/fx, (v − cy)/fy, 1)
        rx = (np.arange(d_w.shape[1]) - K_w[0, 2]) / K_w[0, 0]
        ry = (np.arange(d_w.shape[0]) - K_w[1, 2]) / K_w[1, 1]
        n_ray = (plane.n[0] * rx[None, :] + plane.n[1] * ry[:, None] + plane.n[2]).astype(np.float32)
        fg = ok[win] & ~rob[win] & (d_w * n_ray + np.float32(plane.d) > clearance(d_w, self.noise, c))
        t2 = time.perf_counter()
        tm.plane_ms = (t2 - t1) * 1e3
        labels, sizes = depth_clusters(d_w, fg, c)
        n_big = int((sizes >= self.mask_cfg.min_pixels).sum())  # candidates: labels 0 .. n_big − 1
        t3 = time.perf_counter()
        tm.cluster_ms = (t3 - t2) * 1e3
        if n_big == 0:
            reason = Reason.TOO_FEW_PIXELS if fg.any() else Reason.NOT_IN_VIEW
            return Segment(None, reason, plane, timing=tm)
        P, pix = backproject(d_w, K_w, (labels >= 0) & (labels < n_big), return_pixels=True)
        rgb = None if frame.rgb is None else frame.rgb[win]
        scores = score_clusters(
            labels, n_big, P, pix, self.shape, c, rgb=rgb, prior_T_cam_obj=prior, margin=margin
        )
        cands = [s for s in scores if s.fits and s.size * s.colour >= c.min_score]
        # near the prediction: the tracked object; away from it (or without one) the model itself
        # must explain the cluster, and only once the object was missed for redetect_frames (so
        # the window is the whole image whenever the model fit runs)
        near = [s for s in cands if s.near] if prior is not None else []
        pool = near
        if not near and (prior is None or self.lost_frames >= c.redetect_frames):
            pool = self._model_fit(frame, labels, [s for s in cands if prior is None or not s.near], Twc)
        mask, best = None, None
        if pool:
            best = max(pool, key=lambda s: s.total)
            m = labels == best.label
            if near:  # pieces of the object cut apart by an occluder (a finger in front of it)
                m = self._grow(m, labels, d_w, K_w, [s.label for s in near if s.label != best.label])
            # fragments touching it behind a depth jump (a cup's handle in front of its body)
            ring = dilate(m, c.attach_px) & ~m & (labels >= 0)
            mask = np.zeros((Hh, W), bool)
            mask[win] = self._grow(m, labels, d_w, K_w, np.unique(labels[ring]))
        tm.score_ms = (time.perf_counter() - t3) * 1e3
        reason = None if mask is not None else Reason.NO_MATCHING_CLUSTER
        return Segment(mask, reason, plane, scores, best, tm)

    def _table(self, depth: np.ndarray, K: np.ndarray, sample: np.ndarray, Twc: np.ndarray | None) -> Plane:
        """The table plane in this frame's camera frame: fitted (:func:`fit_table_plane`) on the
        ``sample`` pixels every ``plane_refit_frames`` frames; in between, the last fitted plane
        (static in the world) carried into this camera frame by ``Twc`` (4, 4)."""
        c = self.cfg
        last = self._plane_world
        if Twc is not None and last is not None and self._frame - last[2] < c.plane_refit_frames:
            n_w, e_w = last[0], last[1]  # world plane: n_w · p_world + e_w = 0
            n_c = Twc[:3, :3].T @ n_w
            return Plane(n_c, float(n_w @ Twc[:3, 3] + e_w), True, 0)
        plane = fit_table_plane(backproject(depth, K, sample), Twc, c, self.noise, self.rng)
        if Twc is not None and plane.fitted:
            n_w = Twc[:3, :3] @ plane.n
            self._plane_world = (n_w, plane.d - float(n_w @ Twc[:3, 3]), self._frame)
        return plane

    def _model_fit(
        self, frame: RgbdFrame, labels: np.ndarray, fit: list[ClusterScore], Twc: np.ndarray | None
    ) -> list[ClusterScore]:
        """The clusters of ``fit`` a quick registration of the model explains
        (:attr:`ClusterScore.model_fit` ≥ ``fit_min_score``), their ``total`` = size × colour ×
        model fit.

        A cluster that fails while wholly in view is remembered by its world-frame centroid for
        ``fit_memory_frames`` frames and skipped meanwhile (the shelf and the wall do not move),
        so a long search costs one check per background cluster now and then.
        """
        c = self.cfg
        if self._fit_reg is None:
            reg = dataclasses.replace(
                self.pcfg.registration,
                cold_hypotheses=c.fit_hypotheses,
                cold_axis_sweep=0,
                refine_top_k=1,
                refine_iterations=c.fit_iterations,
            )
            self._fit_reg = IcpRegistrar(self.obj, dataclasses.replace(self.pcfg, registration=reg))
        self._rejected = [(p, k) for p, k in self._rejected if self._frame - k < c.fit_memory_frames]
        out = []
        for sc in fit:
            m = labels == sc.label
            p_world = None
            if Twc is not None:
                p_world = transform_points(Twc, backproject(frame.depth, frame.K, m).mean(0)[None])[0]
                if any(np.linalg.norm(p_world - p) < c.fit_memory_radius for p, _ in self._rejected):
                    continue
            r = self._fit_reg.register(frame, m)
            T = r.T_cam_obj if r.T_cam_obj is not None else r.extras.get("rejected_T_cam_obj")
            # a fit the image border cuts (a fragment of the shelf at the edge) cannot be refuted
            # by the depth beyond the border: weigh it by the part of the model inside the image
            inside = 0.0 if T is None else in_image_fraction(np.asarray(T), self._fit_reg.cloud, frame)
            # the model's silhouette must agree with the depth around the cluster (consistency: a
            # fragment of a larger surface leaves model points off the mask at matching depth, or
            # in front of farther depth); the ICP inlier fraction only has to pass registration's
            # bar (it is low for large objects in noisy depth even at the right pose)
            cons, icp_fit = r.extras.get("consistency", 0.0), r.extras.get("icp_fitness", 0.0)
            ok_icp = icp_fit >= self.pcfg.registration.min_score
            sc.model_fit = float(cons**2 * inside) if ok_icp else 0.0
            if sc.model_fit >= c.fit_min_score:
                sc.total = sc.size * sc.colour * sc.model_fit
                out.append(sc)
            elif p_world is not None and inside >= _WHOLE_IN_VIEW:
                # (a cluster the border cuts may be the object coming into view: check it again)
                self._rejected.append((p_world, self._frame))
        return out

    def _grow(
        self, mask: np.ndarray, labels: np.ndarray, depth: np.ndarray, K: np.ndarray, extra: Iterable[int]
    ) -> np.ndarray:
        """``mask`` with each cluster of ``extra`` (largest first) added while the union's extent
        stays within the object's (1 + size_tolerance) × diameter (all at once when they fit)."""
        extra = sorted(int(x) for x in extra)
        if not extra:
            return mask
        limit = (1.0 + self.cfg.size_tolerance) * self.shape.diameter
        grown = mask | np.isin(labels, extra)
        if _extent(backproject(depth, K, grown)) <= limit:
            return grown
        for lab in extra:
            grown = mask | (labels == lab)
            if _extent(backproject(depth, K, grown)) <= limit:
                mask = grown
        return mask

    # ----------------------------------------------------------------- Detector / MaskTracker
    def detect(self, frame: RgbdFrame, text: str) -> Detection:
        """The mask of the object named in ``text`` (raises for unknown/ambiguous names); only the
        model's own object can be found (reason ``not_in_scene`` for any other known name)."""
        name = resolve_target(text, self.known)
        if name != self.obj.name:
            return Detection(name=name, mask=None, reason=Reason.NOT_IN_SCENE)
        seg = self.segment(frame)
        self.last = seg
        if seg.mask is None:
            return Detection(name=name, mask=None, reason=seg.reason)
        n = int(seg.mask.sum())
        return Detection(name=name, mask=seg.mask, box=mask_box(seg.mask), n_pixels=n, score=seg.chosen.total)

    def init(self, frame: RgbdFrame, detection: Detection) -> MaskResult:
        """Start tracking the detected object (its mask is this frame's)."""
        self.name = detection.name
        self.lost_frames = 0
        if detection.mask is None:
            return self.update(frame)
        self.last_box = mask_box(detection.mask)
        return MaskResult(detection.mask, n_pixels=detection.n_pixels, n_mask=detection.n_pixels)

    def update(self, frame: RgbdFrame, prior_T_cam_obj: np.ndarray | None = None) -> MaskResult:
        """This frame's mask, or a loss with its reason; ``prior_T_cam_obj`` as in :meth:`segment`."""
        if self.name is None:
            return MaskResult(None, reason=Reason.NOT_INITIALISED)
        seg = self.segment(frame, prior_T_cam_obj)
        self.last = seg
        if seg.mask is None:
            self.lost_frames += 1
            return MaskResult(None, reason=seg.reason)
        self.lost_frames = 0
        self.last_box = mask_box(seg.mask)
        n = int(seg.mask.sum())
        return MaskResult(seg.mask, n_pixels=n, n_mask=n)


def sphere_window(
    c_cam: np.ndarray, radius: float, K: np.ndarray, shape: tuple[int, int]
) -> tuple[slice, slice]:
    """(rows, columns) of the pixel box that holds the image of the sphere of ``radius`` (m)
    about the camera-frame point ``c_cam`` (3,); the whole image when the sphere reaches the
    camera plane."""
    if c_cam[2] - radius <= 1e-3:
        return slice(0, shape[0]), slice(0, shape[1])
    corners = c_cam + radius * _CUBE  # (8, 3): the projection of a box is spanned by its corners
    u = K[0, 0] * corners[:, 0] / corners[:, 2] + K[0, 2]
    v = K[1, 1] * corners[:, 1] / corners[:, 2] + K[1, 2]
    u0, u1 = (int(np.clip(x, 0, shape[1])) for x in (np.floor(u.min()), np.ceil(u.max()) + 1))
    v0, v1 = (int(np.clip(x, 0, shape[0])) for x in (np.floor(v.min()), np.ceil(v.max()) + 1))
    return slice(v0, max(v1, v0)), slice(u0, max(u1, u0))


def window_intrinsics(K: np.ndarray, win: tuple[slice, slice]) -> np.ndarray:
    """Intrinsics (3, 3) of the image window ``win`` (rows, columns) of a camera with ``K``."""
    Kw = np.array(K, float, copy=True)
    Kw[0, 2] -= win[1].start or 0
    Kw[1, 2] -= win[0].start or 0
    return Kw


def _extent(P: np.ndarray) -> float:
    """Largest extent (m) of points ``P`` (N, 3) along their principal axes."""
    c = P.mean(0)
    proj = (P - c) @ np.linalg.eigh(np.cov((P - c).T))[1]
    return float((proj.max(0) - proj.min(0)).max())


def in_image_fraction(T_cam_obj: np.ndarray, cloud, frame: RgbdFrame) -> float:
    """Fraction of the model's camera-facing surface points (object pose ``T_cam_obj`` (4, 4),
    model cloud with normals) that project inside the image of ``frame``, in front of the camera."""
    R, t = T_cam_obj[:3, :3], T_cam_obj[:3, 3]
    p = cloud.points @ R.T + t  # (M, 3) camera frame
    n = cloud.normals @ R.T
    facing = (n * p).sum(1) < 0
    p = p[facing & (p[:, 2] > 1e-3)]
    if not facing.any():
        return 0.0
    K = frame.K
    Hh, W = frame.shape
    u = K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2]
    v = K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]
    return float(((u >= 0) & (u < W) & (v >= 0) & (v < Hh)).sum() / facing.sum())


def mask_iou(mask: np.ndarray | None, truth: np.ndarray | None) -> float:
    """Intersection over union of two (H, W) bool masks; NaN when both are empty or missing."""
    a = np.zeros(0, bool) if mask is None else np.asarray(mask, bool)
    b = np.zeros(0, bool) if truth is None else np.asarray(truth, bool)
    if a.size == 0 and b.size == 0:
        return float("nan")
    if a.size == 0:
        a = np.zeros_like(b)
    if b.size == 0:
        b = np.zeros_like(a)
    union = int((a | b).sum())
    return float((a & b).sum() / union) if union else float("nan")
