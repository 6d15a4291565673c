"""The robot model seen from a live camera: the robot-alone depth that perception without ground truth
removes from a real frame.

The sensor mask (:mod:`karl.perception.depth_segmentation`) subtracts the robot's own pixels (the
fingers in front of the lens, an arm link in view) by rendering the robot's MuJoCo model at its joint
state from the camera.  In simulation the camera *is* the model's wrist camera.  On a real cell the
camera has its own intrinsics and the mount the hand-eye calibration measured, so :class:`RobotModelView`
builds the robot's scene with the model's wrist camera moved to that mount (``T_flange_cam``, OpenCV axes,
flange = ``tool0``) and renders it on the live image grid:

* MuJoCo's cameras have square pixels and a centred principal point; a real ``K`` (fx ≠ fy, cx, cy off
  centre) is met by rendering a centred camera with focal length ``f = max(fx, fy)`` on an image large
  enough to hold every live pixel's ray, and resampling (nearest pixel, so no depth is blended across an
  edge) at ``u' = f (u − cx) / fx + c'``, ``v' = f (v − cy) / fy + c'``: the same optical centre and axes,
  so z-depth carries over unchanged.  A ``K`` that already is the model camera's skips the resampling.
* The joint state comes from the robot (:meth:`RobotModelView.set_state`: joint angles, rad, and the
  gripper's opening, m), once per frame, before the frame is segmented.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from karl.errors import KarlError
from karl.geometry import invert, mat_to_quat
from karl.objects.spec import ObjectSpec
from karl.perception.camera import T_CAMGL_CAMCV, RgbdFrame, WristCamera
from karl.robot.camera import CameraIntrinsics
from karl.sim.config import CameraConfig, load_camera_config

#: px of margin around the live image's rays in the render (rounding of the resampling map).
RENDER_MARGIN_PX = 2
#: |K − K_model| (px) below which a live K counts as the model camera's own (no resampling).
SAME_K_TOLERANCE_PX = 1e-6


def _site_T(model: mujoco.MjModel, data: mujoco.MjData, name: str) -> np.ndarray:
    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name)
    T = np.eye(4)
    T[:3, :3] = data.site_xmat[sid].reshape(3, 3)
    T[:3, 3] = data.site_xpos[sid]
    return T


def render_camera_for(intrinsics: CameraIntrinsics, base: CameraConfig) -> tuple[CameraConfig, np.ndarray | None]:
    """The centred, square-pixel camera config that covers ``intrinsics``' image, and the (H, W, 2)
    float32 resampling map from live pixels to render pixels (None when no resampling is needed)."""
    K = np.asarray(intrinsics.K, float)
    if K.shape != (3, 3) or not (K[0, 0] > 0 and K[1, 1] > 0):
        raise KarlError(f"camera intrinsics K must be a 3x3 matrix with positive fx, fy (got {K.tolist()})")
    W, H = int(intrinsics.width), int(intrinsics.height)
    if W <= 0 or H <= 0:
        raise KarlError(f"camera image size must be positive (got {W} x {H})")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    centred = np.array([[fy, 0, (W - 1) / 2], [0, fy, (H - 1) / 2], [0, 0, 1.0]])
    if np.abs(K - centred).max() <= SAME_K_TOLERANCE_PX:
        fovy = float(np.rad2deg(2 * np.arctan(0.5 * H / fy)))
        return dataclasses.replace(base, width=W, height=H, fovy_deg=fovy, near=intrinsics.near,
                                   far=intrinsics.far), None
    f = max(fx, fy)
    half_w = f * max(cx + 0.5, W - 0.5 - cx) / fx + RENDER_MARGIN_PX
    half_h = f * max(cy + 0.5, H - 0.5 - cy) / fy + RENDER_MARGIN_PX
    Wr, Hr = 2 * int(np.ceil(half_w)), 2 * int(np.ceil(half_h))
    fovy = float(np.rad2deg(2 * np.arctan(0.5 * Hr / f)))
    cfg = dataclasses.replace(base, width=Wr, height=Hr, fovy_deg=fovy, near=intrinsics.near, far=intrinsics.far)
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    mx = f * (u - cx) / fx + (Wr - 1) / 2
    my = f * (v - cy) / fy + (Hr - 1) / 2
    return cfg, np.stack([mx, my], axis=-1).astype(np.float32)


class RobotModelView:
    """The robot's MuJoCo model posed by a live joint state and seen by a live camera (module docstring).

    Args:
        obj: the target (the scene needs one; it is never rendered: only robot geoms are).
        intrinsics: the live camera's (colour-aligned) intrinsics.
        T_flange_cam: (4, 4) the camera's optical frame (OpenCV axes) in the flange frame, m.
        camera_cfg: camera config whose depth noise and other settings are kept (``camera.toml``).
    """

    def __init__(
        self,
        obj: ObjectSpec,
        intrinsics: CameraIntrinsics,
        T_flange_cam: np.ndarray,
        camera_cfg: CameraConfig | None = None,
    ) -> None:
        from karl.perception.depth_segmentation import RobotDepthRenderer
        from karl.sim.robot import gripper_geometry
        from karl.sim.scene import SceneConfig, build_scene

        T_flange_cam = np.asarray(T_flange_cam, float)
        if T_flange_cam.shape != (4, 4) or not np.isfinite(T_flange_cam).all():
            raise KarlError("T_flange_cam must be a finite 4x4 transform")
        base_cfg = camera_cfg or load_camera_config()
        render_cfg, self._map = render_camera_for(intrinsics, base_cfg)
        self.intrinsics = intrinsics
        scene = SceneConfig(object=obj.name, scene="simple", visual=True)
        # where the camera's parent body sits relative to the flange (fixed: both are on the wrist)
        model0, info0 = build_scene(obj, scene, mode="kinematic", camera_cfg=render_cfg)
        d0 = mujoco.MjData(model0)
        d0.qpos[:] = info0.home_qpos
        mujoco.mj_kinematics(model0, d0)
        body = int(model0.cam_bodyid[info0.camera])
        T_world_body = np.eye(4)
        T_world_body[:3, :3] = d0.xmat[body].reshape(3, 3)
        T_world_body[:3, 3] = d0.xpos[body]
        T_body_camgl = invert(T_world_body) @ _site_T(model0, d0, "tool0") @ T_flange_cam @ invert(T_CAMGL_CAMCV)

        def mount(spec: mujoco.MjSpec) -> None:
            cam = spec.camera("wrist_cam")
            cam.pos = T_body_camgl[:3, 3]
            cam.quat = mat_to_quat(T_body_camgl[:3, :3])
            spec.visual.global_.offwidth = max(spec.visual.global_.offwidth, render_cfg.width)
            spec.visual.global_.offheight = max(spec.visual.global_.offheight, render_cfg.height)

        self.model, self.info = build_scene(obj, scene, mode="kinematic", camera_cfg=render_cfg, decorate=mount)
        self.data = mujoco.MjData(self.model)
        self.data.qpos[:] = self.info.home_qpos
        self.camera = WristCamera(self.model, self.info.camera, render_cfg, noise=False)
        self.renderer = RobotDepthRenderer(self.camera, self.data)
        self._geo = gripper_geometry()
        self.set_state(np.asarray(self.info.home_qpos[self.info.arm_qpos_adr], float), self._geo.max_opening)

    @property
    def renders(self) -> int:
        """Render passes done (as :class:`~karl.perception.depth_segmentation.RobotDepthRenderer`)."""
        return self.renderer.renders

    def set_state(self, q: np.ndarray, opening: float) -> None:
        """Pose the model: joint angles ``q`` (6,) rad and the gripper's inner-face opening, m."""
        q = np.asarray(q, float).reshape(6)
        slide = self._geo.slide(float(opening))
        self.data.qpos[self.info.arm_qpos_adr] = q
        self.data.qpos[self.info.finger_qpos_adr] = slide
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    def T_world_cam(self) -> np.ndarray:
        """(4, 4) the model camera's pose (OpenCV axes) at the last :meth:`set_state`."""
        return self.camera.T_world_cam(self.data)

    def __call__(self, frame: RgbdFrame) -> np.ndarray:
        """(H, W) float32 robot-alone depth on the live image grid, m (0 where no robot is seen)."""
        depth = self.renderer(frame)
        if self._map is None:
            return depth
        import cv2

        return cv2.remap(depth, self._map[..., 0], self._map[..., 1], cv2.INTER_NEAREST,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)

    def close(self) -> None:
        self.camera.close()
