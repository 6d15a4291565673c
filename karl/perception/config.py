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
    oracle: OracleConfig


@lru_cache(maxsize=8)
def load_perception_config(path: Path | None = None) -> PerceptionConfig:
    """Load ``perception.toml`` (the built-in one unless ``path`` is given)."""
    path = path or builtin_path("perception")
    data = read_toml(path)
    check_version(data, PERCEPTION_CONFIG_VERSION, str(path))
    return from_dict(PerceptionConfig, data, str(path))
