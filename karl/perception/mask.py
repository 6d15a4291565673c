"""Target mask from rendered segmentation: detector (Grounding DINO's role) and mask tracker
(the 2-D tracker's role, ToMP in the paper).

In simulation every pixel's geom id is known, so the mask of the target is exact wherever the
target is visible; what these classes add is the logic the pipeline needs around it:

* :class:`SegmentationDetector` resolves the request text to an object name
  (:func:`karl.perception.language.resolve_target`) and returns that object's mask in the frame;
* :class:`SegmentationMaskTracker` keeps the mask frame to frame and reports **loss** when the
  visible part with valid depth falls below ``mask.min_pixels`` — out of view, occluded by the
  shelf or wall, or too close/far for the depth sensor (reason ``depth_out_of_range`` when the
  target is seen but most of its pixels carry no depth).

A real camera would put a text-prompted detector and a video object tracker behind the same
:class:`~karl.perception.protocols.Detector` / :class:`~karl.perception.protocols.MaskTracker`
protocols.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import numpy as np

from karl.errors import KarlError
from karl.perception.camera import RgbdFrame, valid_depth
from karl.perception.config import MaskConfig, load_perception_config
from karl.perception.language import resolve_target
from karl.perception.protocols import Detection, MaskResult, Reason


def mask_box(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """Inclusive pixel bounding box ``(u0, v0, u1, v1)`` of a mask, None when empty."""
    rows = np.flatnonzero(mask.any(1))
    if len(rows) == 0:
        return None
    cols = np.flatnonzero(mask.any(0))
    return int(cols[0]), int(rows[0]), int(cols[-1]), int(rows[-1])


def assess_mask(frame: RgbdFrame, mask: np.ndarray, cfg: MaskConfig) -> tuple[int, int, str | None]:
    """(valid-depth pixels, mask pixels, loss reason or None) of a target mask in ``frame``: lost
    when fewer than ``cfg.min_pixels`` of its pixels carry depth."""
    n_mask = int(mask.sum())
    if n_mask == 0:
        return 0, 0, Reason.NOT_IN_VIEW
    n_valid = int((mask & valid_depth(frame.depth)).sum())
    if n_valid >= cfg.min_pixels:
        return n_valid, n_mask, None
    if n_mask >= cfg.min_pixels and n_valid < cfg.min_valid_depth_fraction * n_mask:
        return n_valid, n_mask, Reason.DEPTH_OUT_OF_RANGE
    return n_valid, n_mask, Reason.TOO_FEW_PIXELS


class SegmentationDetector:
    """Language → object name → its mask from the frame's segmentation.

    Args:
        targets: object name → geom ids (the object's pixels) for every object this detector can
            see (in a karl scene, one entry: the target object, ids from
            :func:`karl.perception.camera.object_geom_ids`).
        known: every known name with aliases (e.g. :func:`karl.perception.language.known_objects`);
            defaults to the names of ``targets``.  A name known but absent from ``targets`` gives
            reason ``not_in_scene``.
        cfg: mask thresholds.
    """

    def __init__(
        self,
        targets: Mapping[str, Iterable[int]],
        known: Mapping[str, Iterable[str]] | Iterable[str] | None = None,
        cfg: MaskConfig | None = None,
    ) -> None:
        self.targets = {k: np.asarray(list(v), np.int32) for k, v in targets.items()}
        if not self.targets:
            raise KarlError("SegmentationDetector needs at least one target")
        self.known = known if known is not None else {k: () for k in self.targets}
        self.cfg = cfg or load_perception_config().mask

    def detect(self, frame: RgbdFrame, text: str) -> Detection:
        """The mask of the object named in ``text`` (raises for unknown/ambiguous names)."""
        name = resolve_target(text, self.known)
        if name not in self.targets:
            return Detection(name=name, mask=None, reason=Reason.NOT_IN_SCENE)
        if frame.geom_ids is None:
            raise KarlError("SegmentationDetector needs a rendered frame with geom_ids")
        mask = np.isin(frame.geom_ids, self.targets[name])
        n_valid, n_mask, reason = assess_mask(frame, mask, self.cfg)
        if reason is not None:
            return Detection(name=name, mask=None, n_pixels=n_valid, reason=reason)
        return Detection(
            name=name, mask=mask, box=mask_box(mask), n_pixels=n_valid, score=float(n_valid / max(n_mask, 1))
        )


class SegmentationMaskTracker:
    """Frame-to-frame target mask from segmentation with loss detection.

    ``init`` takes the detection (its name selects the geom ids); ``update`` returns the mask
    of each new frame or a loss with its reason.  ``lost_frames`` counts consecutive losses.
    """

    def __init__(self, targets: Mapping[str, Iterable[int]], cfg: MaskConfig | None = None) -> None:
        self.targets = {k: np.asarray(list(v), np.int32) for k, v in targets.items()}
        self.cfg = cfg or load_perception_config().mask
        self.ids: np.ndarray | None = None
        self.lost_frames = 0
        self.last_box: tuple[int, int, int, int] | None = None

    def init(self, frame: RgbdFrame, detection: Detection) -> MaskResult:
        if detection.name not in self.targets:
            raise KarlError(f"mask tracker has no target {detection.name!r}; has {sorted(self.targets)}")
        self.ids = self.targets[detection.name]
        self.lost_frames = 0
        return self.update(frame)

    def update(self, frame: RgbdFrame, prior_T_cam_obj: np.ndarray | None = None) -> MaskResult:
        """This frame's mask from the segmentation (``prior_T_cam_obj`` is not needed: ignored)."""
        if self.ids is None:
            return MaskResult(None, reason=Reason.NOT_INITIALISED)
        if frame.geom_ids is None:
            raise KarlError("SegmentationMaskTracker needs rendered frames with geom_ids")
        mask = np.isin(frame.geom_ids, self.ids)
        n_valid, n_mask, reason = assess_mask(frame, mask, self.cfg)
        if reason is not None:
            self.lost_frames += 1
            return MaskResult(None, n_pixels=n_valid, n_mask=n_mask, reason=reason)
        self.lost_frames = 0
        self.last_box = mask_box(mask)
        return MaskResult(mask, n_pixels=n_valid, n_mask=n_mask)
