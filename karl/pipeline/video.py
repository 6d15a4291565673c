"""Render simulator states to frames (overview + wrist camera side by side) and write MP4."""

from __future__ import annotations

import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from karl.errors import KarlError  # noqa: E402
from karl.objects.spec import ObjectSpec  # noqa: E402
from karl.sim.config import SceneConfig  # noqa: E402
from karl.sim.scene import build_scene  # noqa: E402


def pose_scene(model: mujoco.MjModel, data: mujoco.MjData, info, q: np.ndarray, p_world_obj: np.ndarray,
               q_world_obj: np.ndarray, closed: bool) -> None:
    """Pose a kinematic-mode scene (``info``: its :func:`~karl.sim.scene.build_scene` info): arm joints
    ``q`` (6,) rad, the object at ``p_world_obj`` (3,) m / ``q_world_obj`` (4,) wxyz, the fingers
    drawn partly closed when ``closed``; then ``mj_forward``."""
    data.qpos[:] = info.home_qpos
    data.qpos[info.arm_qpos_adr] = q
    oa = info.object_qpos_adr
    data.qpos[oa : oa + 3] = p_world_obj
    data.qpos[oa + 3 : oa + 7] = q_world_obj
    data.qpos[info.finger_qpos_adr] = info.gripper.slide_travel * (0.6 if closed else 0.0)
    mujoco.mj_forward(model, data)


class SceneRenderer:
    """Colour frames of a visual copy of the scene, posed from kinematic-mode state."""

    def __init__(self, obj: ObjectSpec, scene: str = "simple", size: tuple[int, int] = (360, 480)) -> None:
        self.model, self.info = build_scene(obj, SceneConfig(object=obj.name, scene=scene, visual=True), mode="kinematic")
        self.data = mujoco.MjData(self.model)
        h, w = size
        try:
            self.overview = mujoco.Renderer(self.model, h, w)
            self.wrist = mujoco.Renderer(self.model, h, int(h * 4 / 3))
        except Exception as e:  # noqa: BLE001 - GL errors come in several types
            raise KarlError(
                f"cannot create an OpenGL context for rendering ({e}); set MUJOCO_GL=egl (or osmesa) and install "
                f"the system packages libegl1 and libgl1-mesa-dri (or libosmesa6)"
            ) from None

    def frame(self, q: np.ndarray, p_world_obj: np.ndarray, q_world_obj: np.ndarray, closed: bool) -> np.ndarray:
        d = self.data
        pose_scene(self.model, d, self.info, q, p_world_obj, q_world_obj, closed)
        self.overview.update_scene(d, camera="overview")
        a = self.overview.render()
        self.wrist.update_scene(d, camera="wrist_cam")
        b = self.wrist.render()
        return np.concatenate([a, b], axis=1)

    def close(self) -> None:
        self.overview.close()
        self.wrist.close()


def write_mp4(path: Path, frames: list[np.ndarray], fps: float) -> None:
    """Write RGB frames to an MP4 file (OpenCV, mp4v codec) via a temporary file."""
    import cv2

    if not frames:
        raise KarlError("no frames to write")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.mp4")
    h, w = frames[0].shape[:2]
    wr = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not wr.isOpened():
        raise KarlError(f"OpenCV cannot write MP4 to {path}")
    for f in frames:
        wr.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    wr.release()
    os.replace(tmp, path)
