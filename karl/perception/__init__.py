"""Eye-on-hand perception: camera rendering, language → target, mask tracking, 6-D pose
registration and tracking from rendered RGB-D, and oracle perception for batched runs.

Stages (see ``docs/perception.md`` for what replaces which network of the paper):

1. :func:`resolve_target` + :class:`DepthMaskTracker` — text → object → mask from the depth and
   the robot model (Grounding DINO); :class:`SegmentationDetector` does it from the renderer's
   segmentation (ground truth, for comparison);
2. :class:`DepthMaskTracker` (or :class:`SegmentationMaskTracker`) — mask frame to frame, loss
   detection (ToMP);
3. :class:`IcpRegistrar` — hypotheses + point-to-plane ICP + depth/mask scoring (FoundationPose);
4. :class:`IcpPoseTracker` — frame-to-frame ICP (BundleTrack + R2D2);
5. :func:`oracle_observe` — ground truth + measured noise, frustum/occlusion visibility;
   :mod:`karl.perception.registration_model` — measured success/latency of re-registration for the oracle env.

Importing this package sets ``MUJOCO_GL=egl`` unless it is already set (MuJoCo reads the
variable once, on its first import).
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from karl.perception.camera import (
    RenderError,
    RgbdFrame,
    WristCamera,
    apply_depth_noise,
    backproject,
    backproject_world,
    camera_pose_cv,
    object_geom_ids,
)
from karl.perception.config import PerceptionConfig, load_perception_config
from karl.perception.depth_segmentation import DepthMaskTracker, RobotDepthRenderer, mask_iou
from karl.perception.language import (
    AmbiguousTargetError,
    UnknownTargetError,
    known_objects,
    resolve_target,
)
from karl.perception.mask import SegmentationDetector, SegmentationMaskTracker
from karl.perception.metrics import (
    add,
    add_s,
    object_symmetry,
    rotation_error,
    rotation_error_vector,
    translation_error,
)
from karl.perception.model_points import ModelCloud, model_cloud, sample_surface
from karl.perception.oracle import (
    OracleNoise,
    OraclePerception,
    frustum_visibility,
    occluded_keypoints,
    oracle_observe,
)
from karl.perception.protocols import (
    Detection,
    Detector,
    MaskResult,
    MaskTracker,
    PoseRegistrar,
    PoseResult,
    PoseTracker,
    Reason,
)
from karl.perception.registration import IcpRegistrar
from karl.perception.rendered import MASK_SOURCES, PerceptionStep, RenderedPerception, build_perception
from karl.perception.tracking import IcpPoseTracker

__all__ = [
    "MASK_SOURCES",
    "AmbiguousTargetError",
    "DepthMaskTracker",
    "Detection",
    "Detector",
    "IcpPoseTracker",
    "IcpRegistrar",
    "MaskResult",
    "MaskTracker",
    "ModelCloud",
    "OracleNoise",
    "OraclePerception",
    "PerceptionConfig",
    "PerceptionStep",
    "PoseRegistrar",
    "PoseResult",
    "PoseTracker",
    "Reason",
    "RenderError",
    "RenderedPerception",
    "RgbdFrame",
    "RobotDepthRenderer",
    "SegmentationDetector",
    "SegmentationMaskTracker",
    "UnknownTargetError",
    "WristCamera",
    "add",
    "add_s",
    "apply_depth_noise",
    "backproject",
    "backproject_world",
    "build_perception",
    "camera_pose_cv",
    "frustum_visibility",
    "known_objects",
    "load_perception_config",
    "mask_iou",
    "model_cloud",
    "object_geom_ids",
    "object_symmetry",
    "occluded_keypoints",
    "oracle_observe",
    "resolve_target",
    "rotation_error",
    "rotation_error_vector",
    "sample_surface",
    "translation_error",
]
