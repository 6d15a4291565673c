"""Schema of ``karl/config/perception.toml``: mask thresholds, ICP, hypotheses, tracking, oracle noise.

Units: metres, pixels, degrees only where a field name says ``_deg``.  The ``[oracle]`` table is
*measured* (``python -m karl.perception.calibration``), not chosen; the others are tuning
parameters.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from karl.config.schema import builtin_path, check_version, from_dict, read_toml
from karl.errors import ConfigError

#: Version of ``perception.toml`` this schema reads.
PERCEPTION_CONFIG_VERSION = 1

#: FoundationPose's re-registration budget in the paper (KARL §IV-B): fewer than 60 hypotheses.
MAX_SEEDED_HYPOTHESES = 60


@dataclass(frozen=True)
class MaskConfig:
    """Target mask from segmentation."""

    min_pixels: int
    """Mask pixels with valid depth below which the target counts as lost, px."""
    min_valid_depth_fraction: float
    """Fraction of mask pixels with in-range depth below which the loss reason is depth range."""

    def validate(self) -> None:
        if self.min_pixels < 1 or not 0 <= self.min_valid_depth_fraction <= 1:
            raise ConfigError("mask.min_pixels ≥ 1 and 0 ≤ min_valid_depth_fraction ≤ 1 required")


@dataclass(frozen=True)
class ModelConfig:
    """Model point cloud sampled on the object's surface."""

    n_points: int
    """Surface samples, object frame."""
    seed: int
    """Seed of the surface sampler (the model cloud is deterministic)."""


@dataclass(frozen=True)
class IcpConfig:
    """Point-to-plane ICP (shared by registration and tracking)."""

    corr_dist_start: float
    """Correspondence rejection distance at the first iteration, m."""
    corr_dist_end: float
    """Correspondence rejection distance at the last iteration (geometric schedule), m."""
    inlier_dist: float
    """Distance under which an observed point counts as explained by the model (fitness), m."""
    huber: float
    """Huber kernel width of the point-to-plane residual, m."""
    point_to_point_weight: float
    """Weight λ of the point-to-point term beside point-to-plane (dimensionless)."""
    min_correspondences: int
    """Fewer valid correspondences than this stop ICP with no update."""
    converge_step: float
    """Stop when the update is below this (m, and rad), checked per hypothesis."""

    def validate(self) -> None:
        if not 0 < self.corr_dist_end <= self.corr_dist_start:
            raise ConfigError("icp: need 0 < corr_dist_end ≤ corr_dist_start")


@dataclass(frozen=True)
class ScoreConfig:
    """Depth-and-mask consistency of a pose hypothesis (rendered model points vs observation)."""

    depth_tolerance: float
    """|z_model − z_observed| under which a projected model point agrees with the depth, m."""
    free_space_tolerance: float
    """A model point with observed depth farther than z_model + this is a free-space violation, m."""
    mask_dilate_px: int
    """Dilation of the observed mask before testing projected model points, px."""
    weight_fitness: float
    """Exponent of the ICP fitness in the combined score."""
    weight_consistency: float
    """Exponent of the depth/mask consistency in the combined score."""


@dataclass(frozen=True)
class RegistrationConfig:
    """Hypotheses + ICP (FoundationPose's role)."""

    min_points: int
    """Fewer back-projected mask points than this: no pose, reason ``too_few_points``."""
    cold_hypotheses: int
    """Rotation hypotheses of a cold start (uniform over SO(3), deterministic)."""
    cold_upright_yaws: int
    """Cold start: upright poses (object z = world up) added at this many yaws (0: none)."""
    seeded_hypotheses: int
    """Hypotheses of a start seeded with a prior pose (≤ 60, as in the paper)."""
    seeded_rot_spread_deg: float
    """Largest rotation (deg) between the prior and a seeded hypothesis."""
    coarse_points: int
    """Observed points per hypothesis in the coarse ICP stage."""
    coarse_iterations: int
    coarse_corr_dist: float
    """Correspondence rejection distance at the first coarse iteration, m (hypotheses start far)."""
    refine_top_k: int
    """Best coarse hypotheses refined further (distinct ones, see ``distinct_deg``/``distinct_m``)."""
    distinct_deg: float
    """Refined hypotheses differ pairwise by more than this rotation (deg) ..."""
    distinct_m: float
    """... or this translation (m)."""
    cold_axis_sweep: int
    """Cold start only: the best coarse pose is also refined turned about the object's z axis in this
    many equal steps (near-symmetric objects such as a cup whose handle is barely visible)."""
    refine_points: int
    refine_iterations: int
    min_score: float
    """Best combined score below this: no pose, reason ``low_score``."""

    def validate(self) -> None:
        if not 1 <= self.seeded_hypotheses <= MAX_SEEDED_HYPOTHESES:
            raise ConfigError(f"registration.seeded_hypotheses must be in [1, {MAX_SEEDED_HYPOTHESES}]")
        if self.cold_hypotheses < 1 or self.refine_top_k < 1 or self.min_points < 6:
            raise ConfigError("registration: need cold_hypotheses ≥ 1, refine_top_k ≥ 1, min_points ≥ 6")


@dataclass(frozen=True)
class TrackingConfig:
    """Frame-to-frame ICP (BundleTrack's role)."""

    n_points: int
    iterations: int
    lost_fitness: float
    """Fitness below this flags the track as lost."""
    collapse_ratio: float
    """Fitness below this fraction of its running mean also flags a loss."""
    fitness_ema: float
    """Weight of the newest frame in the running mean of the fitness."""
    max_step: float
    """A frame-to-frame jump larger than this (m) is a loss (the track slid off)."""
    constant_velocity: bool
    """Predict the camera-frame pose with the last frame-to-frame motion before ICP."""


#: Table-plane sources of :class:`SegmentationConfig`.
PLANE_SOURCES = ("ransac", "known")


@dataclass(frozen=True)
class SegmentationConfig:
    """Target mask from the sensor data (:mod:`karl.perception.depth_segmentation`).

    The table plane and the robot (the MuJoCo model rendered at the joint state) are removed from
    the depth, the rest is cut into clusters at depth jumps, and the cluster the object's model
    fits best (size, colour when the frame has one, nearness to the predicted pose) is the mask.
    """

    plane: str
    """``ransac``: fitted every frame among the points near the known table plane; ``known``: the
    plane ``z_world = table_height`` itself (needs the frame's camera pose)."""
    table_height: float
    """Height of the table top in the world frame, m (karl scenes: 0)."""
    plane_window: float
    """RANSAC samples only points within this of the known plane, and rejects a fit whose offset
    from it exceeds this, m."""
    plane_max_tilt_deg: float
    """A fitted plane's normal may differ from the known one's by at most this, deg."""
    ransac_iterations: int
    ransac_points: int
    """Points sampled from the frame for RANSAC (deterministic stride)."""
    plane_min_inliers: int
    """Fewer RANSAC inliers than this: the known plane is used, points."""
    plane_refit_frames: int
    """RANSAC runs every this many frames; in between, the last fitted plane (static in the
    world) is carried into the camera frame by the camera pose (1: every frame)."""
    clearance_min: float
    """A point is table (or below it) when its height above the plane is below
    max(clearance_min, clearance_sigmas × σ(z)), m; σ(z) from ``camera.toml [depth_noise]``."""
    clearance_sigmas: float
    robot_depth_tolerance: float
    """An observed pixel no more than this in front of the rendered robot surface is robot, m."""
    robot_dilate_px: int
    """The rendered robot silhouette is grown by this many pixels (calibration, edge pixels), px."""
    jump_min: float
    """8-neighbour pixels join one cluster when their depths differ by less than
    max(jump_min, jump_rel × z), m."""
    jump_rel: float
    attach_px: int
    """Smaller clusters within this many pixels of the chosen one join it when the union still
    fits the model (a cup's handle, cut off from the body by a depth jump), px."""
    size_tolerance: float
    """A cluster whose largest extent exceeds (1 + size_tolerance) × the model diameter is not the
    object."""
    track_margin: float
    """Temporal gate: cluster points must lie within the object's bounding sphere about the
    predicted pose, grown by this, m ..."""
    track_margin_growth: float
    """... plus this per consecutive frame without a mask, m ..."""
    track_margin_max: float
    """... up to this, m."""
    min_track_overlap: float
    """Fraction of a cluster's points inside that sphere below which it is not the tracked object."""
    redetect_frames: int
    """After this many consecutive frames without a mask, clusters away from the prediction are
    considered too, each checked by a quick registration of the model."""
    fit_hypotheses: int
    """Detection without a prior: rotations of the quick registration that checks each candidate
    cluster against the model (plus the upright ones of ``registration.cold_upright_yaws``)."""
    fit_iterations: int
    """ICP iterations of that check's refinement."""
    fit_min_score: float
    """A candidate whose quick registration scores below this (depth/mask consistency² × the
    fitted model's in-image fraction) is not the object."""
    fit_memory_frames: int
    """A failed candidate is skipped for this many frames ..."""
    fit_memory_radius: float
    """... when a cluster's world-frame centroid lies within this of the failed one's, m."""
    colour_weight: float
    """Exponent of the colour score (0: colour ignored; used only when the frame has RGB)."""
    colour_sigma: float
    """Chromaticity distance at which the colour score falls to exp(−1/2) (chromaticity: rgb / sum)."""
    min_score: float
    """Best cluster score below this: no mask."""

    def validate(self) -> None:
        if self.plane not in PLANE_SOURCES:
            raise ConfigError(f"segmentation.plane must be one of {PLANE_SOURCES} (got {self.plane!r})")
        counts = (self.ransac_iterations, self.plane_refit_frames)
        if min(counts) < 1 or self.ransac_points < 3 or self.robot_dilate_px < 0:
            raise ConfigError(
                "segmentation: need ransac_iterations ≥ 1, ransac_points ≥ 3, robot_dilate_px ≥ 0, "
                "plane_refit_frames ≥ 1"
            )
        if not 0 <= self.min_track_overlap <= 1 or self.jump_min <= 0 or self.colour_sigma <= 0:
            raise ConfigError(
                "segmentation: need 0 ≤ min_track_overlap ≤ 1, jump_min > 0, colour_sigma > 0"
            )


@dataclass(frozen=True)
class OracleConfig:
    """Noise of the oracle, measured from the rendered pipeline (stages 3–4).

    Noise is applied in the camera frame: ``T_cam_obj_meas = Exp(δ) · T_cam_obj`` with
    ``δ = (δp, δθ)``; ``δp`` per camera axis (x right, y down, z forward), ``δθ`` a rotation
    vector in the camera frame.  Successive errors of one track are AR(1) with coefficient ``rho``.
    """

    source: str
    """Command and date that produced the numbers."""
    n_frames: int
    """Frames the statistics were measured on."""
    pos_bias_cam: tuple[float, float, float]
    """Mean translation error per camera axis, m."""
    pos_sigma_cam: tuple[float, float, float]
    """Standard deviation of the translation error per camera axis, m."""
    rot_sigma_deg: tuple[float, float, float]
    """Standard deviation of the rotation-vector error per camera axis, deg."""
    rho: float
    """Lag-1 autocorrelation of the error along one track (at the camera rate)."""
    outlier_fraction: float
    """Frames outside the Gaussian core: rotation error > 15° (not sampled by the oracle)."""
    pos_sigma_world: float
    """RMS translation error per axis over all frames, outliers included, m (for the EKF's R)."""
    rot_sigma_world_deg: float
    """RMS rotation-vector error per axis over all frames, outliers included, deg (for the EKF's R)."""
    kept_fraction: float
    """Fraction of in-view frames the rendered tracker kept (informative)."""

    def validate(self) -> None:
        if any(s < 0 for s in self.pos_sigma_cam + self.rot_sigma_deg) or not -1 < self.rho < 1:
            raise ConfigError("oracle: sigmas must be ≥ 0 and |rho| < 1")

    @property
    def rot_sigma_rad(self) -> np.ndarray:
        return np.deg2rad(np.asarray(self.rot_sigma_deg))


@dataclass(frozen=True)
class PerceptionConfig:
    version: int
    mask: MaskConfig
    model: ModelConfig
    icp: IcpConfig
    score: ScoreConfig
    registration: RegistrationConfig
    tracking: TrackingConfig
    segmentation: SegmentationConfig
    oracle: OracleConfig


@lru_cache(maxsize=8)
def load_perception_config(path: Path | None = None) -> PerceptionConfig:
    """Load ``perception.toml`` (the built-in one unless ``path`` is given)."""
    path = path or builtin_path("perception")
    data = read_toml(path)
    check_version(data, PERCEPTION_CONFIG_VERSION, str(path))
    return from_dict(PerceptionConfig, data, str(path))
