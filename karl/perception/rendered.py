"""The rendered perception loop of Algorithm 1 (without the EKF): detect → mask → register/track.

:class:`RenderedPerception` strings the four stages together the way KARL §IV does:

* first frame: the request text → detector → mask → cold
  :class:`~karl.perception.registration.IcpRegistrar` → tracker initialised;
* every frame: the mask tracker (given the predicted pose); mask lost → no pose and
  re-registration flagged; mask back (or the tracker's fitness collapsed) → **seeded**
  re-registration with the prior the caller passes (the EKF mean, world frame) or, without one,
  the last estimate; otherwise frame-to-frame :class:`~karl.perception.tracking.IcpPoseTracker`.

The mask comes from one of two sources (:data:`MASK_SOURCES`, :func:`build_perception`):

* ``sensor`` (the default of ``karl run`` and ``karl bench perception``): depth only, with the
  table plane and the robot (its model at the joint state) removed and the cluster that fits the
  object's model kept (:class:`~karl.perception.depth_segmentation.DepthMaskTracker`);
* ``gt``: the renderer's segmentation buffer, exact (:class:`~karl.perception.mask.SegmentationDetector`,
  :class:`~karl.perception.mask.SegmentationMaskTracker`), kept for comparison.

Each step returns a :class:`PerceptionStep` with the pose (camera and world frames), the mask,
the stage that produced it and per-stage timings.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from karl.geometry import invert
from karl.objects.spec import ObjectSpec
from karl.perception.camera import RgbdFrame
from karl.perception.config import PerceptionConfig, load_perception_config
from karl.perception.mask import SegmentationDetector, SegmentationMaskTracker
from karl.perception.protocols import Detection, PoseResult, Reason
from karl.perception.registration import IcpRegistrar
from karl.perception.tracking import IcpPoseTracker

if TYPE_CHECKING:
    import mujoco

    from karl.perception.camera import WristCamera
    from karl.perception.depth_segmentation import DepthMaskTracker

#: Where the target's mask comes from: the sensor data (depth, robot model) or the renderer's
#: segmentation (ground truth, for comparison).
MASK_SOURCES = ("sensor", "gt")

#: ``PerceptionStep.status`` values.
TRACKED = "tracked"
REGISTERED_COLD = "registered_cold"
REGISTERED_SEEDED = "registered_seeded"
MASK_LOST = "mask_lost"
POSE_FAILED = "pose_failed"
NOT_STARTED = "not_started"


@dataclass
class PerceptionStep:
    """One frame of the rendered perception loop.

    Attributes:
        T_cam_obj, T_world_obj: (4, 4) pose estimate, None when there is none this frame.
        status: one of ``tracked``, ``registered_cold``, ``registered_seeded``, ``mask_lost``,
            ``pose_failed``, ``not_started``.
        reason: why there is no pose (a :class:`~karl.perception.protocols.Reason`), else None.
        track_lost: the tracker's fitness collapsed this frame (then re-registration ran).
        mask_ms, pose_ms: wall time of the mask stage and of tracking/registration, ms.
        results: the stage results of this frame (for diagnostics).
        mask: (H, W) bool target mask of this frame, None when lost.
        mask_cpu_ms, pose_cpu_ms: CPU time of this thread in the two stages, ms (unlike the wall
            times, not inflated when other processes share the cores).
    """

    T_cam_obj: np.ndarray | None
    T_world_obj: np.ndarray | None
    status: str
    reason: str | None = None
    track_lost: bool = False
    mask_ms: float = 0.0
    pose_ms: float = 0.0
    results: list[PoseResult] = field(default_factory=list)
    mask: np.ndarray | None = None
    mask_cpu_ms: float = 0.0
    pose_cpu_ms: float = 0.0

    @property
    def visible(self) -> bool:
        """The mask is present (the EKF gets a measurement only when a pose is present too)."""
        return self.status not in (MASK_LOST, NOT_STARTED)


class RenderedPerception:
    """Stages 1–4 on rendered frames.

    Args:
        obj: the target object.
        targets: object name → geom ids visible in the scene (see
            :func:`karl.perception.camera.object_geom_ids`): the ground-truth mask source.
        known: names and aliases for the language stage (default: the names of ``targets``).
        cfg: perception config.
        masks: a detector and mask tracker on sensor data (a
            :class:`~karl.perception.depth_segmentation.DepthMaskTracker`) used instead of the
            segmentation of ``targets``.
    """

    def __init__(
        self,
        obj: ObjectSpec,
        targets: Mapping[str, Iterable[int]] | None = None,
        known: Mapping[str, Iterable[str]] | Iterable[str] | None = None,
        cfg: PerceptionConfig | None = None,
        *,
        masks: DepthMaskTracker | None = None,
    ) -> None:
        self.cfg = cfg or load_perception_config()
        if masks is not None:
            self.detector, self.masks = masks, masks
        elif targets is not None:
            self.detector = SegmentationDetector(targets, known, self.cfg.mask)
            self.masks = SegmentationMaskTracker(targets, self.cfg.mask)
        else:
            raise ValueError("RenderedPerception needs segmentation targets or a sensor mask tracker")
        self.registrar = IcpRegistrar(obj, self.cfg)
        self.tracker = IcpPoseTracker(obj, self.cfg, registrar=self.registrar)
        self.detection: Detection | None = None
        self._need_reg = True
        self._registered_once = False
        self._last_T_world_obj: np.ndarray | None = None
        self._posed_last = False  # the previous frame produced a pose
        self._mask_cpu_end = 0.0  # thread CPU clock when this frame's mask stage ended, s

    def start(self, frame: RgbdFrame, text: str) -> Detection:
        """Stage 1 on the first frame; raises for unknown/ambiguous text, returns a failed
        detection (with reason) when the object is not seen — call again on a later frame."""
        det = self.detector.detect(frame, text)
        if det.ok:
            self.detection = det
            self.masks.init(frame, det)
        return det

    def step(self, frame: RgbdFrame, prior_T_world_obj: np.ndarray | None = None) -> PerceptionStep:
        """Process one frame (after :meth:`start` succeeded)."""
        c0 = time.thread_time()
        out = self._step(frame, prior_T_world_obj)
        c2 = time.thread_time()
        c1 = min(max(self._mask_cpu_end, c0), c2)
        out.mask_cpu_ms, out.pose_cpu_ms = (c1 - c0) * 1e3, (c2 - c1) * 1e3
        return out

    def _step(self, frame: RgbdFrame, prior_T_world_obj: np.ndarray | None) -> PerceptionStep:
        self._mask_cpu_end = time.thread_time()
        if self.detection is None:
            return PerceptionStep(None, None, NOT_STARTED, reason=Reason.NOT_INITIALISED)
        Twc = np.eye(4) if frame.T_world_cam is None else np.asarray(frame.T_world_cam, float)
        t0 = time.perf_counter()
        m = self.masks.update(frame, prior_T_cam_obj=self._predicted(Twc, prior_T_world_obj))
        mask_ms = (time.perf_counter() - t0) * 1e3
        self._mask_cpu_end = time.thread_time()
        if m.lost:
            self._posed_last = False
            self._need_reg = True
            self.tracker.reset()
            return PerceptionStep(None, None, MASK_LOST, reason=m.reason, mask_ms=mask_ms)
        results: list[PoseResult] = []
        track_lost = False
        t1 = time.perf_counter()
        if not self._need_reg and self.tracker.initialised:
            r = self.tracker.track(frame, m.mask)
            results.append(r)
            if r.ok:
                return self._done(r.T_cam_obj, Twc, TRACKED, mask_ms, t1, results, m.mask)
            track_lost = True
        # (re-)registration: seeded with the caller's prior, else the last estimate, else cold
        prior_w = prior_T_world_obj if prior_T_world_obj is not None else self._last_T_world_obj
        prior = invert(Twc) @ prior_w if (prior_w is not None and self._registered_once) else None
        r = self.registrar.register(frame, m.mask, prior)
        results.append(r)
        if not r.ok and prior is not None:  # a wrong prior must not block reacquisition
            r = self.registrar.register(frame, m.mask, None)
            results.append(r)
        if not r.ok:
            self._posed_last = False
            self._need_reg = True
            step = PerceptionStep(
                None,
                None,
                POSE_FAILED,
                reason=r.reason,
                track_lost=track_lost,
                mask_ms=mask_ms,
                pose_ms=(time.perf_counter() - t1) * 1e3,
                results=results,
                mask=m.mask,
            )
            return step
        self.tracker.init(
            r.T_cam_obj, Twc, prev_T_world_obj=self._last_T_world_obj if self._posed_last else None
        )
        self._need_reg = False
        self._registered_once = True
        status = REGISTERED_SEEDED if r.extras.get("seeded") else REGISTERED_COLD
        out = self._done(r.T_cam_obj, Twc, status, mask_ms, t1, results, m.mask)
        out.track_lost = track_lost
        return out

    def _predicted(self, Twc: np.ndarray, prior_T_world_obj: np.ndarray | None) -> np.ndarray | None:
        """Predicted ``T_cam_obj`` (4, 4) for a frame taken at ``Twc`` (the mask tracker's temporal
        prior): the pose tracker's constant-velocity prediction while it tracks, else the caller's
        prior (the EKF mean, world frame) or the last estimate; None before the first pose."""
        if not self._need_reg and self.tracker.initialised:
            return self.tracker.predict(Twc)
        prior_w = prior_T_world_obj if prior_T_world_obj is not None else self._last_T_world_obj
        return invert(Twc) @ prior_w if (prior_w is not None and self._registered_once) else None

    def _done(self, T_cam_obj, Twc, status, mask_ms, t1, results, mask) -> PerceptionStep:
        T_world_obj = Twc @ T_cam_obj
        self._last_T_world_obj = T_world_obj
        self._posed_last = True
        return PerceptionStep(
            T_cam_obj,
            T_world_obj,
            status,
            mask_ms=mask_ms,
            pose_ms=(time.perf_counter() - t1) * 1e3,
            results=results,
            mask=mask,
        )


def build_perception(
    obj: ObjectSpec,
    mask: str,
    *,
    camera: WristCamera,
    data: mujoco.MjData,
    object_geoms: Iterable[int] | None = None,
    cfg: PerceptionConfig | None = None,
    seed: int = 0,
) -> RenderedPerception:
    """The rendered perception of ``obj`` with its mask from ``mask`` (one of :data:`MASK_SOURCES`).

    Args:
        camera: the wrist camera that renders the frames.
        data: the state the frames are rendered in (``sensor``: the robot's joint state is read
            from it to render the robot alone).
        object_geoms: the object's geom ids (``gt`` only: its pixels in the segmentation).
        cfg: perception config.
        seed: seeds the sensor segmenter's RANSAC.
    """
    from karl.errors import UnknownNameError

    if mask not in MASK_SOURCES:
        raise UnknownNameError("mask source", mask, MASK_SOURCES)
    cfg = cfg or load_perception_config()
    if mask == "gt":
        if object_geoms is None:
            raise ValueError("the ground-truth mask needs the object's geom ids")
        return RenderedPerception(obj, {obj.name: object_geoms}, cfg=cfg)
    from karl.perception.depth_segmentation import DepthMaskTracker, RobotDepthRenderer

    robot = RobotDepthRenderer(camera, data)
    masks = DepthMaskTracker(obj, robot, cfg=cfg, noise=camera.cfg.depth_noise, seed=seed)
    return RenderedPerception(obj, cfg=cfg, masks=masks)
