"""The :class:`Camera` protocol: a wrist RGB-D camera with known intrinsics and mount.

A camera delivers timestamped frames whose depth is aligned to the colour image (one pixel grid, one
intrinsic matrix ``K``), as :class:`karl.perception.camera.RgbdFrame`: depth float32 metres along the
optical axis, 0 = no return; colour (H, W, 3) uint8 RGB or None; ``t`` on the robot's clock (s).
``T_world_cam`` of a live frame is None: the camera does not know where it is, the control loop
computes it from the joint state and the mount, ``T_world_cam = T_world_base · T_base_flange ·
T_flange_cam``.

``T_flange_cam`` (4, 4) is the camera's optical frame (OpenCV: x right, y down, z forward) in the
flange frame, m: from the model in simulation, from the hand-eye calibration on hardware
(``karl calibrate hand-eye`` writes it to the camera config's ``[hand_eye]`` table).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from karl.perception.camera import RgbdFrame


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of the (colour-aligned) image.

    Attributes:
        width, height: image size, px.
        K: (3, 3) OpenCV intrinsic matrix (fx, fy, cx, cy in px).
        near, far: valid depth range, m.
        model: what produced the frames, e.g. ``"sim"``, ``"L515"``, ``"D435"``.
    """

    width: int
    height: int
    K: np.ndarray
    near: float
    far: float
    model: str = "sim"

    def as_dict(self) -> dict:
        """JSON-able form (for session files)."""
        return {
            "width": self.width,
            "height": self.height,
            "K": np.asarray(self.K).tolist(),
            "near": self.near,
            "far": self.far,
            "model": self.model,
        }


@runtime_checkable
class Camera(Protocol):
    """A wrist RGB-D camera (see the module docstring)."""

    @property
    def intrinsics(self) -> CameraIntrinsics:
        """Intrinsics of the frames :meth:`read` returns."""
        ...

    @property
    def T_flange_cam(self) -> np.ndarray:
        """(4, 4) mount: the optical frame in the flange frame, m."""
        ...

    def read(self) -> RgbdFrame:
        """The newest frame (blocks until one is there)."""
        ...

    def close(self) -> None:
        """Release the device."""
        ...
