"""Log one ``karl run`` episode to a Rerun recording (``.rrd``), for the Rerun viewer.

:class:`RerunRecorder` is an episode observer of :func:`karl.pipeline.run.run_episode`
(``start`` once after the initial registration, ``step`` after every control step, ``finish``
with the summary).  It needs the optional extra ``rerun`` (``pip install "karl[rerun]"``).

Entity paths (world frame: z up, the robot base at robot.toml's base_pos, the origin by default; metres;
quaternions stored in Rerun's xyzw order):

=====================================  ===================================================================
``world/scene/<body>``                 pose of every body of the visual scene (arm links, gripper, fingers,
                                       object at its true pose, table), Transform3D per step
``world/scene/<body>/<geom>``          the body's visual geoms as meshes in the body frame (static)
``world/camera``                       wrist camera pose ``T_world_cam`` (OpenCV: x right, y down, z forward)
``world/camera/image``                 its pinhole intrinsics ``K`` (static)
``world/camera/image/rgb``             colour (JPEG), ``…/depth`` z-depth (uint16 mm, 0 = no return),
                                       ``…/mask`` the object's rendered segmentation (1 = object), and with
                                       rendered perception ``…/pipeline_mask``, the mask the pipeline used
                                       (absent on frames where it lost the object)
``world/object/true``                  ground-truth object pose, with its bounding box (half extents)
``world/object/estimate``              the pose the controller uses (perception, or the EKF while lost)
``world/object/ekf``                   the EKF mean pose
``world/ekf/position_3sigma``          the EKF's 3σ position ellipsoid (eigen-decomposition of ``P_pp``)
``world/grasp``                        the selected grasp ``T_world_grasp = T_world_obj_est @ T_obj_grasp``
``world/tcp``                          the tool centre point
``plots/…``                            scalars: gripper closed (0/1), grasp phase, distance to the grasp (m),
                                       3σ position radius (m), fresh perception pose (0/1), TCP speed (m/s)
``events``                             text log: phase changes, closures and their verdicts, perception
                                       status changes, the outcome
=====================================  ===================================================================

Timelines: ``step`` (control step, 0 = the initial registration) and ``sim_time`` (s).

The camera images are the recorder's own render of the same state through the same camera model
(size, intrinsics, depth noise), so an oracle-perception episode has images too; ``mask`` is the
rendered segmentation of the object's geoms (the ground truth the pipeline's mask is scored against).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from karl.errors import KarlError
from karl.extras import require_extra
from karl.geometry.rotations import mat_to_quat


#: Geom groups of karl scenes: 0 static (table), 1 object collision parts, 2 visual, 3 collision.
_STATIC_GROUP, _OBJECT_COLLISION_GROUP, _VISUAL_GROUP = 0, 1, 2
#: Axis length of the logged pose frames, m.
AXIS_LENGTH_M = 0.06
#: JPEG quality of the logged colour images (0-100).
JPEG_QUALITY = 90
#: Depth images are stored as uint16 millimetres (Rerun's ``meter`` = units per metre).
DEPTH_UNITS_PER_M = 1000.0


def _name(text: str, fallback: str) -> str:
    """An entity-path part from a MuJoCo name (letters, digits, ``_`` and ``-`` only)."""
    return re.sub(r"[^A-Za-z0-9_-]", "_", text) or fallback


def _xyzw(q_wxyz: np.ndarray) -> list[float]:
    """Rerun's quaternion order (x, y, z, w) from karl's and MuJoCo's (w, x, y, z)."""
    w, x, y, z = (float(v) for v in q_wxyz)
    return [x, y, z, w]


def _rgba8(rgba: np.ndarray) -> list[int]:
    return [int(round(255 * float(np.clip(c, 0.0, 1.0)))) for c in rgba]


def _primitive_mesh(geom_type: int, size: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(vertices (V, 3), faces (F, 3)) of a MuJoCo primitive in its geom frame, or None (plane)."""
    import trimesh

    g = mujoco.mjtGeom
    r = float(size[0])
    if geom_type == g.mjGEOM_BOX:
        m = trimesh.creation.box(extents=2.0 * np.asarray(size[:3]))
    elif geom_type == g.mjGEOM_SPHERE:
        m = trimesh.creation.icosphere(subdivisions=2, radius=r)
    elif geom_type == g.mjGEOM_ELLIPSOID:
        m = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
        m.apply_scale(np.asarray(size[:3]))
    elif geom_type == g.mjGEOM_CYLINDER:
        m = trimesh.creation.cylinder(radius=r, height=2.0 * float(size[1]), sections=32)
    elif geom_type == g.mjGEOM_CAPSULE:
        m = trimesh.creation.capsule(radius=r, height=2.0 * float(size[1]), count=[16, 16])
    else:  # planes (the floor: Rerun draws its own grid), height fields, SDFs
        return None
    return np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)


def _geom_mesh(model: mujoco.MjModel, g: int) -> tuple[np.ndarray, np.ndarray] | None:
    """(vertices (V, 3) in the geom's body frame, m; faces (F, 3)) of geom ``g``, or None."""
    if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
        mid = int(model.geom_dataid[g])
        v0, nv = int(model.mesh_vertadr[mid]), int(model.mesh_vertnum[mid])
        f0, nf = int(model.mesh_faceadr[mid]), int(model.mesh_facenum[mid])
        verts = np.asarray(model.mesh_vert[v0 : v0 + nv], float)
        faces = np.asarray(model.mesh_face[f0 : f0 + nf], np.int64)
    else:
        prim = _primitive_mesh(int(model.geom_type[g]), model.geom_size[g])
        if prim is None:
            return None
        verts, faces = prim
    R_body_geom = np.empty(9)
    mujoco.mju_quat2Mat(R_body_geom, model.geom_quat[g])
    verts = verts @ R_body_geom.reshape(3, 3).T + model.geom_pos[g]
    return verts, faces


def _shown_geoms(model: mujoco.MjModel) -> list[int]:
    """Geoms a person should see: static and visual ones, and collision parts only of bodies
    without a visual geom (primitive objects)."""
    group = model.geom_group
    vis_bodies = set(model.geom_bodyid[group == _VISUAL_GROUP].tolist())
    out = []
    for g in range(model.ngeom):
        if group[g] in (_STATIC_GROUP, _VISUAL_GROUP) or (
            group[g] == _OBJECT_COLLISION_GROUP and int(model.geom_bodyid[g]) not in vis_bodies
        ):
            out.append(g)
    return out


def position_ellipsoid(P_pp: np.ndarray, n_sigma: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Half sizes (3,) m and orientation (wxyz) of the ``n_sigma`` ellipsoid of a position covariance.

    ``P_pp`` (3, 3) m² = V diag(λ) Vᵀ; the half sizes are ``n_sigma·sqrt(λ)`` along the columns of V,
    the orientation is V made a proper rotation (det +1).
    """
    lam, V = np.linalg.eigh(0.5 * (P_pp + P_pp.T))
    if np.linalg.det(V) < 0:
        V[:, 0] = -V[:, 0]
    return n_sigma * np.sqrt(np.maximum(lam, 0.0)), mat_to_quat(V)


class RerunRecorder:
    """Writes an episode to ``path`` (a Rerun ``.rrd`` file); see the module docstring for its layout.

    Args:
        path: output file (``.rrd``); its folder is created.
        seed: seeds the depth noise of the recorder's camera render.
        application_id: Rerun application id (groups recordings in the viewer).
    """

    def __init__(self, path: Path | str, *, seed: int = 0, application_id: str = "karl") -> None:
        self.rr = require_extra("rerun", "rerun", "karl run --rerun")
        self.path = Path(path)
        if self.path.suffix != ".rrd" or self.path.is_dir():
            raise KarlError(f"--rerun {self.path}: give a file name ending in .rrd")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.rec = self.rr.RecordingStream(application_id)
            self.rec.save(str(self.path))
        except (OSError, RuntimeError) as e:
            raise KarlError(f"--rerun {self.path}: cannot write the recording ({e})") from None
        self.rng = np.random.default_rng(seed)
        self.steps = 0
        self._phase = -1
        self._closures = 0
        self._attempts = 0
        self._held = False
        self._closure_log = 0
        self._status: dict[str, int] = {}
        self._last_status: list[str] = []
        self._camera = None
        self._open = True

    # ------------------------------------------------------------------ observer hooks
    def start(self, sim: Any, perceive: Any = None) -> None:
        """Build the visual scene and log what does not change; then log step 0."""
        from karl.perception.camera import WristCamera, object_geom_ids
        from karl.sim.config import SceneConfig
        from karl.sim.scene import build_scene

        rr, rec = self.rr, self.rec
        obj, scene = sim.obj, sim.cfg.scene
        self.model, self.info = build_scene(obj, SceneConfig(object=obj.name, scene=scene, visual=True),
                                            mode="kinematic")
        self.data = mujoco.MjData(self.model)
        self._camera = WristCamera(self.model, "wrist_cam")
        self._object_geoms = object_geom_ids(self.model, self.info.object_body)
        self._dt = float(sim.cfg.dt)
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._bodies: list[tuple[int, str]] = []
        shown = _shown_geoms(self.model)
        for b in range(1, self.model.nbody):
            self._bodies.append((b, f"world/scene/{_name(self.model.body(b).name, f'body_{b}')}"))
        paths = {0: "world/scene/world", **dict(self._bodies)}
        for g in shown:
            mesh = _geom_mesh(self.model, g)
            if mesh is None:
                continue
            mat = int(self.model.geom_matid[g])
            rgba = self.model.mat_rgba[mat] if mat >= 0 else self.model.geom_rgba[g]
            path = f"{paths[int(self.model.geom_bodyid[g])]}/{_name(self.model.geom(g).name, f'geom_{g}')}"
            rec.log(path, rr.Mesh3D(vertex_positions=mesh[0], triangle_indices=mesh[1], albedo_factor=_rgba8(rgba)),
                    static=True)
        cam = self._camera
        rec.log("world/camera/image", rr.Pinhole(image_from_camera=cam.K, width=cam.width, height=cam.height,
                                                 camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.1),
                static=True)
        labels = rr.AnnotationContext([(0, "background", (0, 0, 0, 0)), (1, obj.name, (255, 64, 32, 160))])
        for part in ("mask", "pipeline_mask"):
            rec.log(f"world/camera/image/{part}", labels, static=True)
        half = np.asarray(obj.extent, float)
        for part, colour in (("true", (40, 200, 80)), ("estimate", (60, 140, 255)), ("ekf", (250, 180, 30))):
            rec.log(f"world/object/{part}", rr.Boxes3D(half_sizes=[half], colors=[colour]),
                    rr.TransformAxes3D(AXIS_LENGTH_M), static=True)
        for part in ("grasp", "tcp"):
            rec.log(f"world/{part}", rr.TransformAxes3D(AXIS_LENGTH_M), static=True)
        self._log_state(sim, perceive)

    def step(self, k: int, sim: Any, perceive: Any = None) -> None:
        """Log the state after control step ``k`` (1-based)."""
        self.steps = k
        self._log_state(sim, perceive)

    def finish(self, summary: dict[str, Any]) -> None:
        """Log the outcome, flush and close the file."""
        rr = self.rr
        ttg = summary.get("time_to_grasp_s")
        when = f"time to grasp {ttg:.2f} s" if ttg is not None else "no grasp"
        self.rec.log("events", rr.TextLog(
            f"outcome {summary.get('outcome')}: {when}, {summary.get('closures')} closure(s)",
            level=rr.TextLogLevel.INFO))
        self.close()

    def close(self) -> None:
        """Flush the recording and release the camera (safe to call twice)."""
        if self._camera is not None:
            self._camera.close()
            self._camera = None
        if self._open:
            self.rec.flush()
            self.rec.disconnect()
            self._open = False

    # ------------------------------------------------------------------ one step
    def _log_state(self, sim: Any, perceive: Any) -> None:
        rr, rec, k = self.rr, self.rec, self.steps
        rec.set_time("step", sequence=k)
        rec.set_time("sim_time", duration=k * self._dt)
        # the visual scene at the simulator's state (as karl.pipeline.video poses it)
        d, info = self.data, self.info
        closed = bool(sim.closed[0])
        d.qpos[:] = info.home_qpos
        d.qpos[info.arm_qpos_adr] = sim.q[0]
        oa = info.object_qpos_adr
        d.qpos[oa : oa + 3] = sim.motion.p_world_obj[0]
        d.qpos[oa + 3 : oa + 7] = sim.motion.q_world_obj[0]
        d.qpos[info.finger_qpos_adr] = info.gripper.slide_travel * (0.6 if closed else 0.0)
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_camlight(self.model, d)
        for b, path in self._bodies:
            rec.log(path, rr.Transform3D(translation=d.xpos[b], quaternion=_xyzw(d.xquat[b])))
        # wrist camera
        frame = self._camera.render(d, rgb=True, rng=self.rng)
        T_world_cam = frame.T_world_cam
        rec.log("world/camera", rr.Transform3D(translation=T_world_cam[:3, 3], mat3x3=T_world_cam[:3, :3]))
        rec.log("world/camera/image/rgb", rr.Image(frame.rgb).compress(jpeg_quality=JPEG_QUALITY))
        depth_mm = np.round(np.clip(frame.depth, 0.0, 65.0) * DEPTH_UNITS_PER_M).astype(np.uint16)
        rec.log("world/camera/image/depth", rr.DepthImage(depth_mm, meter=DEPTH_UNITS_PER_M))
        mask = np.isin(frame.geom_ids, self._object_geoms) & (frame.depth > 0)
        rec.log("world/camera/image/mask", rr.SegmentationImage(mask.astype(np.uint8)))
        own = getattr(perceive, "last_mask", None)  # rendered perception: the pipeline's own mask
        if own is not None and own.shape == mask.shape:
            rec.log("world/camera/image/pipeline_mask", rr.SegmentationImage(own.astype(np.uint8)))
        # poses: truth, the controller's estimate, the EKF mean and its 3σ position ellipsoid
        T_true = sim.true_T_world_obj()[0]
        T_est = np.asarray(sim.T_world_obj_est[0], float)
        for part, T in (("true", T_true), ("estimate", T_est)):
            rec.log(f"world/object/{part}", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        ekf = sim.ekf
        if bool(ekf.initialized[0]):
            T_ekf = ekf.T_world_obj[0]
            rec.log("world/object/ekf", rr.Transform3D(translation=T_ekf[:3, 3], mat3x3=T_ekf[:3, :3]))
            half, q = position_ellipsoid(ekf.P[0, :3, :3])
            rec.log("world/ekf/position_3sigma", rr.Ellipsoids3D(
                centers=[T_ekf[:3, 3]], half_sizes=[half], quaternions=[rr.Quaternion(xyzw=_xyzw(q))],
                colors=[(250, 180, 30, 90)], fill_mode=rr.components.FillMode.Solid))
            rec.log("plots/ekf_pos_sigma3_m", rr.Scalars(float(ekf.pos_sigma3[0])))
        # the selected grasp and the TCP
        T_grasp = T_est @ np.asarray(sim.T_obj_target[0], float)
        rec.log("world/grasp", rr.Transform3D(translation=T_grasp[:3, 3], mat3x3=T_grasp[:3, :3]))
        T_tcp = sim.T_world_tcp()[0]
        rec.log("world/tcp", rr.Transform3D(translation=T_tcp[:3, 3], mat3x3=T_tcp[:3, :3]))
        rec.log("plots/grasp_index", rr.Scalars(float(sim.grasp_idx[0])))
        # gripper, grasp event, perception
        phase = int(sim.phase[0])
        rec.log("plots/gripper_closed", rr.Scalars(float(closed)))
        rec.log("plots/grasp_phase", rr.Scalars(float(phase)))
        rec.log("plots/dist_to_grasp_m", rr.Scalars(float(sim.dist[0])))
        rec.log("plots/fresh_pose", rr.Scalars(float(bool(sim.has_pose[0]))))
        rec.log("plots/tcp_speed_m_s", rr.Scalars(float(getattr(sim, "tcp_speed", np.zeros(1))[0])))
        self._log_events(sim, perceive, phase)

    def _log_events(self, sim: Any, perceive: Any, phase: int) -> None:
        """Text events: closures started, judged, failed or held, gripper phase changes, perception status."""
        from karl.task.grasp_event import PHASE_NAMES

        rr, rec = self.rr, self.rec
        info, warn, debug = rr.TextLogLevel.INFO, rr.TextLogLevel.WARN, rr.TextLogLevel.DEBUG
        events: list[tuple[str, Any]] = []
        closures, attempts, held = int(sim.closures[0]), int(sim.attempts[0]), bool(sim.success[0])
        t = self.steps * self._dt
        if closures > self._closures:
            events.append((f"closure {closures} started at {t:.2f} s, distance to grasp {float(sim.dist[0]):.3f} m",
                           info))
        for _obj, _episode, kin_ok, phys_ok, reason in sim.closure_log[self._closure_log :]:
            verdict = "holds" if phys_ok else f"fails ({reason or 'no reason given'})"
            events.append((f"physics judge: the grasp {verdict}; kinematic judge {'agrees' if kin_ok == phys_ok else 'differs'}",
                           info if phys_ok else warn))
        if attempts > self._attempts:
            events.append((f"closure {closures} failed at {t:.2f} s: the gripper reopens", warn))
        if held and not self._held:
            events.append((f"grasp held at {t:.2f} s: success", info))
        elif phase != self._phase and self._phase >= 0:  # (a held grasp resets the phase to open)
            events.append((f"gripper phase {PHASE_NAMES[self._phase]} -> {PHASE_NAMES[phase]}", debug))
        self._closures, self._attempts, self._held, self._phase = closures, attempts, held, phase
        self._closure_log = len(sim.closure_log)
        status = dict(getattr(perceive, "status", {}) or {})
        new = [s for s, n in status.items() if n > self._status.get(s, 0)]
        if new and new != self._last_status:
            events.append((f"perception: {', '.join(new)}", debug))
        self._last_status, self._status = new, status
        for text, level in events:
            rec.log("events", rr.TextLog(text, level=level))
