"""Wrist RGB-D camera: MuJoCo rendering of depth + segmentation (+ colour on request), a depth
noise model, and back-projection of masked depth to point clouds.

Conventions:

* Images are ``(H, W)`` with row 0 at the top.  Depth is float32 metres along the optical axis
  (z-depth, as a RealSense reports it); **0 means no return** (out of range, dropped edge pixel).
  Code that consumes depth also treats NaN/inf as no return.
* ``T_world_cam`` is the camera pose in the OpenCV convention (x right, y down, z forward).
  MuJoCo cameras look along −z with +y up: ``T_world_camcv = T_world_camgl @ diag(1, −1, −1, 1)``.
* ``geom_ids`` holds the MuJoCo geom id seen at each pixel, −1 for background / non-geoms.
* Objects with a visual mesh (registry objects) are seen through it: their convex collision
  parts (geom group 1) are hidden from the camera; primitives (collision geoms only) stay visible.

Depth and segmentation come from **one** render pass: MuJoCo's segmentation mode fills the colour
buffer with per-geom id colours while the depth buffer holds the same frame's depth, so both are
read back together (half the cost of two ``mujoco.Renderer`` passes).  Colour is a second pass,
with shadows and reflections off, and only when asked for (software rendering of colour is slow).

Rendering needs an OpenGL context: ``MUJOCO_GL=egl`` is the default set here (it must be set
before MuJoCo is first imported; ``karl.perception`` sets it on import).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import time
from dataclasses import dataclass

import mujoco
import numpy as np

from karl.errors import KarlError
from karl.geometry import transform_points
from karl.sim.config import CameraConfig, DepthNoiseConfig, load_camera_config

#: OpenGL camera frame (−z forward, +y up) → OpenCV camera frame (z forward, y down).
T_CAMGL_CAMCV = np.diag([1.0, -1.0, -1.0, 1.0])


class RenderError(KarlError):
    """No OpenGL context could be created (or rendering failed)."""


def _mujoco_gl_backend() -> str:
    """The MUJOCO_GL value MuJoCo read when it was first imported (it ignores later changes)."""
    try:
        from mujoco.rendering.classic import gl_context

        return str(getattr(gl_context, "_MUJOCO_GL", os.environ.get("MUJOCO_GL", "")))
    except ImportError:  # pragma: no cover - other MuJoCo layouts
        return os.environ.get("MUJOCO_GL", "")


def _gl_help(err: Exception) -> RenderError:
    backend = _mujoco_gl_backend()
    late = ""
    if backend != os.environ.get("MUJOCO_GL", ""):
        late = (
            f" MuJoCo was imported with MUJOCO_GL={backend!r} before karl.perception set "
            f"{os.environ.get('MUJOCO_GL')!r}: export MUJOCO_GL before starting Python."
        )
    return RenderError(
        f"cannot create an OpenGL context for MuJoCo rendering (MUJOCO_GL={backend!r}): {err}.{late} "
        "Headless rendering needs MUJOCO_GL=egl (GPU or Mesa's software EGL: apt install libegl1 "
        "libgl1-mesa-dri) or MUJOCO_GL=osmesa (apt install libosmesa6), exported before MuJoCo is "
        "first imported; PyOpenGL must be installed."
    )


@dataclass
class RgbdFrame:
    """One camera frame.

    Attributes:
        depth: (H, W) float32 z-depth, m; 0 = no return.
        K: (3, 3) OpenCV intrinsics.
        geom_ids: (H, W) int32 MuJoCo geom id per pixel (−1 = none), or None (real camera).
        rgb: (H, W, 3) uint8 colour, or None when not rendered.
        T_world_cam: (4, 4) camera pose (OpenCV convention), or None when unknown.
        t: time stamp, s.
        render_ms: wall time of the depth + segmentation render, ms (0 for non-rendered frames).
        noise_ms: wall time of the simulated sensor's depth corruption, ms.
    """

    depth: np.ndarray
    K: np.ndarray
    geom_ids: np.ndarray | None = None
    rgb: np.ndarray | None = None
    T_world_cam: np.ndarray | None = None
    t: float = 0.0
    render_ms: float = 0.0
    noise_ms: float = 0.0

    @property
    def shape(self) -> tuple[int, int]:
        return self.depth.shape[0], self.depth.shape[1]


def camera_pose_cv(data: mujoco.MjData, camera: int) -> np.ndarray:
    """``T_world_cam`` (4, 4), OpenCV convention, of MuJoCo camera ``camera`` after kinematics."""
    T = np.eye(4)
    T[:3, :3] = data.cam_xmat[camera].reshape(3, 3)
    T[:3, 3] = data.cam_xpos[camera]
    return T @ T_CAMGL_CAMCV


def valid_depth(depth: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels with a finite, positive depth."""
    d = np.asarray(depth)
    return np.isfinite(d) & (d > 0)


def apply_depth_noise(
    depth: np.ndarray,
    noise: DepthNoiseConfig,
    rng: np.random.Generator,
    *,
    near: float,
    far: float,
) -> np.ndarray:
    """L515-like depth corruption (a new float32 array; 0 = no return).

    * range: returns outside ``[near, far]`` are dropped (always, even with noise disabled);
    * axial noise: ``z += N(0, σ(z))`` with ``σ(z) = base + quad·z²``;
    * edges: a pixel whose depth differs from a 4-neighbour by more than ``edge_jump`` (a depth
      discontinuity: object silhouette) is dropped with probability ``edge_dropout``.
    """
    d = np.array(depth, dtype=np.float32, copy=True)
    ok = valid_depth(d) & (d >= near) & (d <= far)
    if noise.enabled:
        # depth discontinuities, measured on the clean image (missing pixels count as far)
        z = np.where(ok, d, np.float32(far * 2))
        jump = np.zeros(d.shape, bool)
        dv = np.abs(np.diff(z, axis=0)) > noise.edge_jump
        dh = np.abs(np.diff(z, axis=1)) > noise.edge_jump
        jump[1:] |= dv
        jump[:-1] |= dv
        jump[:, 1:] |= dh
        jump[:, :-1] |= dh
        drop = jump & (rng.random(d.shape) < noise.edge_dropout)
        sigma = noise.base + noise.quad * d * d
        d = d + rng.standard_normal(d.shape, dtype=np.float32) * sigma
        ok &= ~drop
        ok &= (d >= near) & (d <= far)
    d[~ok] = 0.0
    return d


def backproject(
    depth: np.ndarray,
    K: np.ndarray,
    mask: np.ndarray | None = None,
    *,
    return_pixels: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (P, 3) of the valid depth pixels inside ``mask`` (all pixels if None).

    With ``return_pixels`` also returns their (P, 2) integer pixel coordinates ``(u, v)``.
    Invalid depth (0, NaN, inf) is skipped, so an empty or all-NaN image gives (0, 3).
    """
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {depth.shape}")
    sel = valid_depth(depth)
    if mask is not None:
        if mask.shape != depth.shape:
            raise ValueError(f"mask {mask.shape} and depth {depth.shape} differ in shape")
        sel &= mask
    v, u = np.nonzero(sel)
    z = depth[v, u].astype(float)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    P = np.column_stack([(u - cx) * z / fx, (v - cy) * z / fy, z])
    if return_pixels:
        return P, np.column_stack([u, v])
    return P


def backproject_world(
    depth: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray, mask: np.ndarray | None = None
) -> np.ndarray:
    """World-frame points (P, 3) of the masked valid depth (see :func:`backproject`)."""
    return transform_points(T_world_cam, backproject(depth, K, mask))


def project(p_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixel coordinates (..., 2) ``(u, v)`` of camera-frame points (..., 3) (z > 0 assumed)."""
    z = p_cam[..., 2]
    zs = np.where(np.abs(z) < 1e-9, 1e-9, z)
    return np.stack([K[0, 0] * p_cam[..., 0] / zs + K[0, 2], K[1, 1] * p_cam[..., 1] / zs + K[1, 2]], -1)


class WristCamera:
    """Renders the wrist camera of a karl scene; one OpenGL context and scene per camera.

    Args:
        model: the compiled scene.
        camera: camera id or name (``"wrist_cam"``).
        cfg: camera config (size, intrinsics, depth range, noise); the built-in one by default.
        noise: apply the depth noise model (None: ``cfg.depth_noise.enabled``).
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        camera: int | str = "wrist_cam",
        cfg: CameraConfig | None = None,
        *,
        noise: bool | None = None,
    ) -> None:
        self.cfg = cfg or load_camera_config()
        self.model = model
        cam = (
            mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
            if isinstance(camera, str)
            else camera
        )
        if not 0 <= cam < model.ncam:
            raise KarlError(f"camera {camera!r} not found in the model")
        self.camera = int(cam)
        self.noise = self.cfg.depth_noise.enabled if noise is None else noise
        fovy = float(model.cam_fovy[self.camera])
        if abs(fovy - self.cfg.fovy_deg) > 1e-6:
            raise KarlError(
                f"camera fovy {fovy}° in the model differs from camera.toml ({self.cfg.fovy_deg}°)"
            )
        self.width, self.height = self.cfg.width, self.cfg.height
        if self.width > model.vis.global_.offwidth or self.height > model.vis.global_.offheight:
            raise KarlError(
                "camera image larger than the model's offscreen buffer (visual.global offwidth/offheight)"
            )
        self.K = self.cfg.K
        self._gl = None
        self._con = None
        try:
            self._gl = mujoco.GLContext(self.width, self.height)
            self._gl.make_current()
            self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100.value)
        except Exception as e:  # every backend fails differently (ImportError, EGLError, RuntimeError)
            self._free()
            raise _gl_help(e) from None
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._con)
        self._con.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(model, maxgeom=2000)
        self._opt = mujoco.MjvOption()
        if _collision_group_duplicates_visuals(model):
            # registry objects carry a visual mesh (group 2) beside their convex collision parts
            # (group 1); a camera sees the visual surface only
            self._opt.geomgroup[OBJECT_COLLISION_GROUP] = 0
        self._cam = mujoco.MjvCamera()
        self._cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._cam.fixedcamid = self.camera
        self._rect = mujoco.MjrRect(0, 0, self.width, self.height)
        self._depth_buf = np.empty((self.height, self.width), np.float32)
        self._seg_buf = np.empty((self.height, self.width, 3), np.uint8)
        extent = model.stat.extent
        self._znear = np.float32(model.vis.map.znear * extent)
        self._zfar = np.float32(model.vis.map.zfar * extent)

    # ------------------------------------------------------------------ rendering
    @property
    def shown_groups(self) -> np.ndarray:
        """(6,) bool: the geom groups this camera renders."""
        return np.asarray(self._opt.geomgroup, bool).copy()

    def T_world_cam(self, data: mujoco.MjData) -> np.ndarray:
        """Camera pose (OpenCV convention) for the current kinematics of ``data``."""
        return camera_pose_cv(data, self.camera)

    def _linear_depth(self, raw: np.ndarray) -> np.ndarray:
        # Reverse-Z perspective depth buffer → metric z-depth (as mujoco.Renderer does it).
        zfar, znear = self._zfar, self._znear
        c = -(zfar + znear) / (zfar - znear)
        dd = -(np.float32(2) * zfar * znear) / (zfar - znear)
        c = np.float32(-0.5) * c - np.float32(0.5)
        dd = np.float32(-0.5) * dd
        return (dd / (raw.astype(np.float64) + c)).astype(np.float32)

    def _segids_to_geoms(self, rgb: np.ndarray) -> np.ndarray:
        seg = (
            rgb[..., 0].astype(np.int32)
            | (rgb[..., 1].astype(np.int32) << 8)
            | (rgb[..., 2].astype(np.int32) << 16)
        )
        n = self._scene.ngeom
        lut = np.full(n + 2, -1, np.int32)
        for g in self._scene.geoms[:n]:
            if g.segid != -1 and g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                lut[g.segid + 1] = g.objid
        return lut[np.clip(seg, 0, n + 1)]

    def render(
        self,
        data: mujoco.MjData,
        *,
        rgb: bool = False,
        rng: np.random.Generator | None = None,
    ) -> RgbdFrame:
        """Render depth + segmentation (one pass) and, if asked, colour (second pass).

        ``data`` must hold current kinematics (``mj_kinematics`` + ``mj_camlight`` or
        ``mj_forward``).  ``rng`` drives the depth noise (needed when noise is on).
        """
        if self._con is None:
            raise RenderError("render called after close()")
        t0 = time.perf_counter()
        self._gl.make_current()
        mujoco.mjv_updateScene(
            self.model, data, self._opt, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL.value, self._scene
        )
        flags = self._scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
        flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
        mujoco.mjr_render(self._rect, self._scene, self._con)
        mujoco.mjr_readPixels(self._seg_buf, self._depth_buf, self._rect, self._con)
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = False
        flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = False
        depth = self._linear_depth(self._depth_buf[::-1])
        geom_ids = self._segids_to_geoms(self._seg_buf[::-1])
        t1 = time.perf_counter()
        render_ms = (t1 - t0) * 1e3
        if self.noise:
            if rng is None:
                raise KarlError("WristCamera.render: depth noise is on, pass rng=np.random.default_rng(seed)")
            depth = apply_depth_noise(depth, self.cfg.depth_noise, rng, near=self.cfg.near, far=self.cfg.far)
        else:
            depth = apply_depth_noise(
                depth, _NO_NOISE, np.random.default_rng(0), near=self.cfg.near, far=self.cfg.far
            )
        noise_ms = (time.perf_counter() - t1) * 1e3
        colour = self.render_rgb() if rgb else None
        return RgbdFrame(
            depth=depth,
            K=self.K,
            geom_ids=geom_ids,
            rgb=colour,
            T_world_cam=self.T_world_cam(data),
            t=float(data.time),
            render_ms=render_ms,
            noise_ms=noise_ms,
        )

    def render_depth(self, data: mujoco.MjData, model: mujoco.MjModel | None = None) -> np.ndarray:
        """Clean z-depth (H, W) float32 in metres (0 where nothing is hit) of ``model`` posed by
        ``data``, from this camera: no segmentation, no sensor noise, no range cut.

        ``model`` defaults to the camera's own; another one must share its meshes and textures
        (a copy with some geoms moved to a hidden group, as
        :class:`karl.perception.depth_segmentation.RobotDepthRenderer` uses to render the robot
        alone).  Uses its own scene, so :meth:`render_rgb` without ``data`` still shows the last
        :meth:`render`.
        """
        if self._con is None:
            raise RenderError("render_depth called after close()")
        if getattr(self, "_depth_scene", None) is None:
            self._depth_scene = mujoco.MjvScene(self.model, maxgeom=2000)
        self._gl.make_current()
        mujoco.mjv_updateScene(
            model or self.model, data, self._opt, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL.value,
            self._depth_scene,
        )
        flags = self._depth_scene.flags  # flat id colours: no lighting, the cheapest pass
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
        flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
        mujoco.mjr_render(self._rect, self._depth_scene, self._con)
        mujoco.mjr_readPixels(None, self._depth_buf, self._rect, self._con)
        depth = self._linear_depth(self._depth_buf[::-1])
        depth[depth >= self._zfar * np.float32(0.999)] = 0.0  # background: nothing was hit
        return depth

    def render_rgb(self, data: mujoco.MjData | None = None, *, shadows: bool = False) -> np.ndarray:
        """Colour image (H, W, 3) uint8; shadows and reflections only with ``shadows=True`` (videos;
        the scene's lights must cast shadows for them to show).  Without ``data`` it reuses the
        scene of the last :meth:`render` call."""
        self._gl.make_current()
        if data is not None:
            mujoco.mjv_updateScene(
                self.model, data, self._opt, None, self._cam, mujoco.mjtCatBit.mjCAT_ALL.value, self._scene
            )
        flags = self._scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = shadows
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = shadows
        out = np.empty((self.height, self.width, 3), np.uint8)
        mujoco.mjr_render(self._rect, self._scene, self._con)
        mujoco.mjr_readPixels(out, None, self._rect, self._con)
        return out[::-1].copy()

    # ------------------------------------------------------------------ lifetime
    def _free(self) -> None:
        if self._con is not None:
            try:
                if self._gl is not None:
                    self._gl.make_current()
                self._con.free()
            except Exception:  # pragma: no cover - best effort at teardown
                pass
        self._con = None
        if self._gl is not None:
            try:
                self._gl.free()
            except Exception:  # pragma: no cover
                pass
        self._gl = None

    def close(self) -> None:
        """Free the OpenGL resources."""
        self._free()

    def __enter__(self) -> WristCamera:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        self._free()


#: Geom group of object collision parts in karl scenes (``karl.sim.scene``); robot collision is 3.
OBJECT_COLLISION_GROUP = 1
#: Geom group of visual geoms in karl scenes.
VISUAL_GROUP = 2


def _collision_group_duplicates_visuals(model: mujoco.MjModel) -> bool:
    """True when every body with group-1 (collision) geoms also has group-2 (visual) geoms."""
    coll = np.where(model.geom_group == OBJECT_COLLISION_GROUP)[0]
    if len(coll) == 0:
        return False
    vis_bodies = set(model.geom_bodyid[model.geom_group == VISUAL_GROUP].tolist())
    return all(int(b) in vis_bodies for b in model.geom_bodyid[coll])


_NO_NOISE = DepthNoiseConfig(enabled=False, base=0.0, quad=0.0, edge_dropout=0.0, edge_jump=1.0)


def object_geom_ids(model: mujoco.MjModel, body: int) -> np.ndarray:
    """Every geom of ``body`` (collision and visual-only): the pixels that make the object's mask."""
    return np.where(model.geom_bodyid == body)[0].astype(np.int32)
