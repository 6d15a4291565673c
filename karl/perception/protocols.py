"""The perception stages as small protocols, and their typed results.

Each stage of Algorithm 1's perception sits behind one protocol so that the paper's networks
(Grounding DINO, a 2D tracker such as ToMP, FoundationPose, BundleTrack) could replace karl's
implementations without touching the pipeline:

=====================  ==========================================  =============================
protocol               karl implementation                         paper component
=====================  ==========================================  =============================
:class:`Detector`      :class:`karl.perception.depth_segmentation.DepthMaskTracker`  Grounding DINO
                       (ground truth: :class:`karl.perception.mask.SegmentationDetector`)
:class:`MaskTracker`   :class:`karl.perception.depth_segmentation.DepthMaskTracker`  ToMP (2D tracker)
                       (ground truth: :class:`karl.perception.mask.SegmentationMaskTracker`)
:class:`PoseRegistrar` :class:`karl.perception.registration.IcpRegistrar`  FoundationPose
:class:`PoseTracker`   :class:`karl.perception.tracking.IcpPoseTracker`  BundleTrack + R2D2
=====================  ==========================================  =============================

Failures are results, not exceptions: every result carries ``reason`` (None on success, else one
of the :class:`Reason` strings) so that bad input (empty or all-NaN depth, a few-pixel mask, a
camera looking away) never surfaces as an error deep inside ICP.  Only user errors (an unknown
target name) raise :class:`~karl.errors.KarlError`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from karl.perception.camera import RgbdFrame


class Reason:
    """Why a stage returned no result (the ``reason`` field of every result)."""

    NOT_IN_VIEW = "not_in_view"
    """No pixel of the target in the image (out of the frustum, fully occluded, looking away)."""
    TOO_FEW_PIXELS = "too_few_pixels"
    """The visible part of the target is below the mask threshold (mostly occluded / leaving view)."""
    DEPTH_OUT_OF_RANGE = "depth_out_of_range"
    """The target is seen but its depth is missing (too close or too far for the sensor)."""
    NO_DEPTH = "no_depth"
    """The depth image holds no valid pixel at all (empty, all zero or all NaN)."""
    TOO_FEW_POINTS = "too_few_points"
    """The masked depth gives fewer 3-D points than registration/tracking needs."""
    LOW_SCORE = "low_score"
    """Registration's best hypothesis is inconsistent with the depth and mask."""
    FITNESS_COLLAPSE = "fitness_collapse"
    """Tracking's ICP fitness fell below its threshold (the track slid off the object)."""
    NOT_INITIALISED = "not_initialised"
    """A tracker was asked to update before it was initialised (or after a loss)."""
    NOT_IN_SCENE = "not_in_scene"
    """The requested target is a known object but not one this detector can see."""
    NO_MATCHING_CLUSTER = "no_matching_cluster"
    """Depth clusters remain after removing the table and the robot, but none fits the object's
    model (too large, or away from the predicted pose)."""


@dataclass
class Detection:
    """Output of a :class:`Detector`: the target's mask in one frame.

    Attributes:
        name: resolved registry name of the target.
        mask: (H, W) bool, or None when not found.
        box: pixel bounding box ``(u0, v0, u1, v1)`` (inclusive), or None.
        n_pixels: mask pixels with valid depth.
        score: detector confidence in [0, 1].
        reason: None on success, else a :class:`Reason`.
    """

    name: str
    mask: np.ndarray | None
    box: tuple[int, int, int, int] | None = None
    n_pixels: int = 0
    score: float = 0.0
    reason: str | None = None

    @property
    def ok(self) -> bool:
        return self.reason is None


@dataclass
class MaskResult:
    """Output of a :class:`MaskTracker` for one frame.

    ``lost`` is True whenever ``reason`` is set; ``mask`` is the target's mask when not lost.
    ``n_pixels`` counts mask pixels with valid depth, ``n_mask`` all mask pixels.
    """

    mask: np.ndarray | None
    n_pixels: int = 0
    n_mask: int = 0
    reason: str | None = None

    @property
    def lost(self) -> bool:
        return self.reason is not None


@dataclass
class PoseResult:
    """A 6-D pose estimate ``T_cam_obj`` (OpenCV camera frame) with its quality.

    Attributes:
        T_cam_obj: (4, 4) object pose in the camera frame, or None on failure.
        fitness: combined quality in [0, 1] (inlier fraction × depth/mask consistency).
        rmse: RMS point-to-plane residual of the inliers, m.
        n_points: observed points used.
        n_hypotheses: pose hypotheses evaluated (1 for tracking).
        ms: wall time of the call, ms.
        reason: None on success, else a :class:`Reason`.
        extras: stage-specific diagnostics (JSON-able).
    """

    T_cam_obj: np.ndarray | None
    fitness: float = 0.0
    rmse: float = float("nan")
    n_points: int = 0
    n_hypotheses: int = 0
    ms: float = 0.0
    reason: str | None = None
    extras: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.reason is None and self.T_cam_obj is not None


@runtime_checkable
class Detector(Protocol):
    """Text + frame → the target's mask (Grounding DINO + box→mask in the paper)."""

    def detect(self, frame: RgbdFrame, text: str) -> Detection: ...


@runtime_checkable
class MaskTracker(Protocol):
    """Keeps the target's 2-D mask from frame to frame and reports loss."""

    def init(self, frame: RgbdFrame, detection: Detection) -> MaskResult: ...

    def update(self, frame: RgbdFrame, prior_T_cam_obj: np.ndarray | None = None) -> MaskResult:
        """The mask in ``frame``; ``prior_T_cam_obj`` (4, 4), the predicted pose in this camera
        frame when there is one, lets a tracker keep to the object it follows."""
        ...


@runtime_checkable
class PoseRegistrar(Protocol):
    """Masked RGB-D + object model → ``T_cam_obj`` (FoundationPose in the paper).

    ``prior_T_cam_obj`` (the EKF mean in camera coordinates) seeds the search; without it the
    start is cold.
    """

    def register(
        self, frame: RgbdFrame, mask: np.ndarray, prior_T_cam_obj: np.ndarray | None = None
    ) -> PoseResult: ...


@runtime_checkable
class PoseTracker(Protocol):
    """Frame-to-frame 6-D tracking from the previous pose (BundleTrack + R2D2 in the paper)."""

    def init(self, T_cam_obj: np.ndarray) -> None: ...

    def track(
        self, frame: RgbdFrame, mask: np.ndarray | None, T_prevcam_cam: np.ndarray | None = None
    ) -> PoseResult: ...
