"""The ``realsense`` backend: an Intel RealSense L515 or D4xx through ``pyrealsense2``.

**Not run on hardware yet** (see ``docs/real-robot.md``).  The pipeline streams depth (z16) and colour
(rgb8) at the same rate; every frame set is aligned to the colour stream (``rs.align``), so depth and
colour share the colour camera's pixel grid and intrinsics (``K`` from the colour stream's
``get_intrinsics``; distortion is not modelled: the L515's and D4xx's colour streams report none or a
small Brown–Conrady model).  Depth is converted to float32 metres with the device's depth scale
(L515: 0.25 mm units, D4xx: 1 mm) and clipped to ``[near, far]`` (0 = no return, as in simulation).
Frames are stamped on arrival with the host's monotonic clock, the clock of the ``rtde`` backend.

The L515 is recognised by its product line ``L500``; the D4xx by ``D400`` (e.g. D435, D455).  Each
gets its own default depth range (L515 0.25–9 m, D4xx 0.2–10 m, narrowed by ``near``/``far``).

``T_flange_cam`` comes from the camera config's ``[hand_eye]`` table (``karl calibrate hand-eye``).
``pyrealsense2`` is imported only here, when the camera is opened.
"""

from __future__ import annotations

import time

import numpy as np

from karl.errors import HardwareError, KarlError, MissingExtraError
from karl.perception.camera import RgbdFrame
from karl.robot.camera import CameraIntrinsics

#: Depth range (m) of each product line.
DEPTH_RANGE = {"L500": (0.25, 9.0), "D400": (0.2, 10.0)}


def _import_pyrealsense2():
    try:
        import pyrealsense2 as rs
    except ImportError:
        raise MissingExtraError(
            "the realsense camera needs pyrealsense2, which is not installed: pip install 'karl[real]' "
            "(or pip install pyrealsense2)"
        ) from None
    return rs


class RealSenseCamera:
    """An L515 / D4xx wrist camera (the :class:`~karl.robot.camera.Camera` protocol; module docstring).

    Args:
        T_flange_cam: (4, 4) mount from the hand-eye calibration, or None before it (then
            :attr:`T_flange_cam` raises; the calibration itself does not need it).
        serial: the device's serial number (the only connected device when None).
        width, height, fps: stream size (px) and rate (Hz), both streams.
        near, far: valid depth range (m), within the device's.
        timeout_ms: longest wait for a frame set.
    """

    name = "realsense"

    def __init__(
        self,
        T_flange_cam: np.ndarray | None = None,
        *,
        serial: str | None = None,
        width: int = 640,
        height: int = 480,
        fps: int = 30,
        near: float = 0.07,
        far: float = 2.0,
        timeout_ms: int = 1000,
    ) -> None:
        rs = _import_pyrealsense2()
        self._rs = rs
        devices = list(rs.context().query_devices())
        if serial is not None:
            devices = [d for d in devices if d.get_info(rs.camera_info.serial_number) == serial]
        if not devices:
            raise HardwareError(
                "no RealSense camera found"
                + (f" with serial {serial}" if serial else "")
                + " (is it plugged into a USB 3 port?)"
            )
        dev = devices[0]
        line = dev.get_info(rs.camera_info.product_line)
        if line not in DEPTH_RANGE:
            raise HardwareError(f"RealSense product line {line!r} is not supported (L500 or D400)")
        self.product = dev.get_info(rs.camera_info.name)
        lo, hi = DEPTH_RANGE[line]
        self.near, self.far = max(near, lo), min(far, hi)
        self._T_flange_cam = None if T_flange_cam is None else np.asarray(T_flange_cam, float).copy()
        self.timeout_ms = int(timeout_ms)
        cfg = rs.config()
        cfg.enable_device(dev.get_info(rs.camera_info.serial_number))
        cfg.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        cfg.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        self._pipe = rs.pipeline()
        try:
            profile = self._pipe.start(cfg)
        except RuntimeError as e:
            raise HardwareError(
                f"cannot start the {self.product} at {width}x{height}@{fps} Hz: {e}"
            ) from None
        self.depth_scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
        self._align = rs.align(rs.stream.color)
        i = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        K = np.array([[i.fx, 0.0, i.ppx], [0.0, i.fy, i.ppy], [0.0, 0.0, 1.0]])
        model = "L515" if line == "L500" else self.product.replace("Intel RealSense ", "")
        self._intr = CameraIntrinsics(int(i.width), int(i.height), K, self.near, self.far, model)

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intr

    @property
    def T_flange_cam(self) -> np.ndarray:
        if self._T_flange_cam is None:
            raise KarlError(
                "the camera mount is unknown: run `karl calibrate hand-eye` (it writes the camera "
                "config's [hand_eye] table)"
            )
        return self._T_flange_cam.copy()

    def read(self) -> RgbdFrame:
        try:
            frames = self._pipe.wait_for_frames(self.timeout_ms)
        except RuntimeError as e:
            raise HardwareError(
                f"no frame from the {self.product} within {self.timeout_ms} ms ({e})"
            ) from None
        t = time.monotonic()
        aligned = self._align.process(frames)
        d, c = aligned.get_depth_frame(), aligned.get_color_frame()
        if not d or not c:
            raise HardwareError(f"the {self.product} delivered an incomplete frame set")
        depth = np.asanyarray(d.get_data()).astype(np.float32) * np.float32(self.depth_scale)
        depth[(depth < self.near) | (depth > self.far)] = 0.0
        rgb = np.asanyarray(c.get_data()).copy()
        return RgbdFrame(depth=depth, K=self._intr.K, rgb=rgb, t=t)

    def close(self) -> None:
        try:
            self._pipe.stop()
        except RuntimeError:  # pragma: no cover - already stopped
            pass
