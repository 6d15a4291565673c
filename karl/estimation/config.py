"""Schema of ``karl/config/ekf.toml``: noise densities, gating, loss handling, adaptivity, grasp guard.

Every field carries its unit.  Angles are given in degrees in the TOML file (``*_deg``) because
people read them; the filter works in radians and uses the ``*_rad`` properties.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from karl.config.schema import builtin_path, check_version, from_dict, read_toml

#: Version of ``ekf.toml`` this schema reads.
EKF_CONFIG_VERSION = 1

LossMode = Literal["last_observation", "predict_only"]


def _positive(name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f"{name} must be a positive finite number (got {value!r})")


@dataclass(frozen=True)
class NoiseConfig:
    """Process and measurement noise."""

    accel_density: float
    """Power spectral density of the white linear acceleration, per world axis, m²/s³."""
    ang_accel_density: float
    """Power spectral density of the white angular acceleration, per world axis, rad²/s³."""
    meas_pos_sigma: float
    """Standard deviation of the measured position, per world axis, m."""
    meas_rot_sigma_deg: float
    """Standard deviation of each component of the measured rotation error (world-frame rotation
    vector ``log(q_meas ⊗ q_true⁻¹)``), deg."""

    def validate(self) -> None:
        for name in ("accel_density", "ang_accel_density", "meas_pos_sigma", "meas_rot_sigma_deg"):
            _positive(name, getattr(self, name))

    @property
    def meas_rot_sigma_rad(self) -> float:
        """``meas_rot_sigma_deg`` in rad."""
        return math.radians(self.meas_rot_sigma_deg)


@dataclass(frozen=True)
class InitConfig:
    """Initial standard deviations when the filter is (re)started from one pose measurement."""

    pos_sigma: float
    """Position, per world axis, m."""
    rot_sigma_deg: float
    """Rotation-vector error, per world axis, deg."""
    vel_sigma: float
    """Linear velocity, per world axis, m/s (the initial mean is zero)."""
    ang_vel_sigma_deg: float
    """Angular velocity, per world axis, deg/s (the initial mean is zero)."""

    def validate(self) -> None:
        for name in ("pos_sigma", "rot_sigma_deg", "vel_sigma", "ang_vel_sigma_deg"):
            _positive(name, getattr(self, name))


@dataclass(frozen=True)
class GatingConfig:
    """Mahalanobis gating of pose measurements."""

    chi2_level: float
    """Probability level of the χ²(6) gate on the innovation, e.g. 0.99; a measurement with
    ``yᵀ S⁻¹ y > chi2.ppf(chi2_level, 6)`` is rejected."""
    reinit_after_rejections: int
    """After this many consecutive gated (rejected) measurements the next one re-initialises the
    filter at the measured pose: a persistent disagreement is a real motion the model missed,
    not an outlier.  0 disables re-initialisation."""

    def validate(self) -> None:
        if not 0.0 < self.chi2_level < 1.0:
            raise ValueError(f"chi2_level must be in (0, 1) (got {self.chi2_level})")
        if self.reinit_after_rejections < 0:
            raise ValueError("reinit_after_rejections must be >= 0")


@dataclass(frozen=True)
class LossConfig:
    """Behaviour while the object mask is lost (no fresh measurement)."""

    mode: LossMode
    """``"predict_only"``: predict, no update (uncertainty grows).  ``"last_observation"``: the
    KARL paper's variant, update with the last accepted observation every step."""
    stale_r_scale: float
    """Multiplier on R when re-using the last observation (``last_observation`` mode), 1."""
    lost_pos_sigma3: float
    """The belief counts as lost when the 3σ position radius exceeds this, m."""
    max_speed: float = math.inf
    """Sustained object speed while coasting (no fresh pose fused since the last prediction), m/s: the
    part of the predicted speed above it decays with time constant :attr:`excess_speed_tau`, so a velocity
    spike seen just before a loss is not extrapolated for seconds.  ``inf`` = plain constant velocity."""
    excess_speed_tau: float = 0.5
    """Time constant of that decay, s (the disruptive motion's spikes last 0.5 s)."""
    bound_to_workspace: bool = False
    """While coasting, keep the predicted position inside the box the caller sets with ``set_bounds``
    (the object's motion box in the workspace) and drop the velocity component pointing out of it."""
    wall_turn_back: float = 0.0
    """Weight in [0, 1] of the hypothesis that a coasting object which reached a wall of that box turned back
    rather than stopped there: the belief is the moment-matched mixture of the two (mean pulled back, covariance
    widened by their spread; :func:`karl.estimation.model.clamp_to_box`).  0 = stopped (the mean stays on the
    wall, as certain as before)."""

    def validate(self) -> None:
        _positive("stale_r_scale", self.stale_r_scale)
        _positive("lost_pos_sigma3", self.lost_pos_sigma3)
        if not self.max_speed > 0.0:
            raise ValueError(f"max_speed must be positive or inf (got {self.max_speed!r})")
        _positive("excess_speed_tau", self.excess_speed_tau)
        if not 0.0 <= self.wall_turn_back <= 1.0:
            raise ValueError(f"wall_turn_back must be in [0, 1] (got {self.wall_turn_back!r})")


@dataclass(frozen=True)
class AdaptiveConfig:
    """Interacting-multiple-model variant (beyond KARL), see :mod:`karl.estimation.adaptive`.

    Two constant-velocity models share the state: the *smooth* one uses ``[noise]``'s densities,
    the *manoeuvre* one the larger densities below; a Markov chain with the given mean sojourn
    times switches between them and the measurements' likelihoods weigh them.
    """

    enabled: bool
    """Use the two-model IMM (:class:`BatchedPoseEKF`, :func:`make_pose_filter`); False: the fixed filter."""
    manoeuvre_accel_density: float
    """White linear-acceleration PSD of the manoeuvre model, per axis, m²/s³."""
    manoeuvre_ang_accel_density: float
    """White angular-acceleration PSD of the manoeuvre model, per axis, rad²/s³."""
    smooth_sojourn_s: float
    """Mean time spent in the smooth model before switching, s."""
    manoeuvre_sojourn_s: float
    """Mean time spent in the manoeuvre model before switching back, s."""
    initial_smooth_prob: float
    """Probability of the smooth model right after (re)initialisation, in (0, 1)."""

    def validate(self) -> None:
        for name in ("manoeuvre_accel_density", "manoeuvre_ang_accel_density", "smooth_sojourn_s",
                     "manoeuvre_sojourn_s"):
            _positive(name, getattr(self, name))
        if not 0.0 < self.initial_smooth_prob < 1.0:
            raise ValueError("initial_smooth_prob must be in (0, 1)")


@dataclass(frozen=True)
class GraspGuardConfig:
    """Premature-grasp guard: when the gripper may close (beyond KARL)."""

    fresh_s: float
    """A pose accepted at most this long ago counts as freshly observed, s."""
    max_pos_sigma3: float
    """Otherwise the 3σ position radius must be below this, m."""
    max_rot_sigma3_deg: float
    """... and the 3σ rotation bound below this, deg."""
    trust_stale_covariance: bool
    """Whether the uncertainty branch may be used in ``last_observation`` mode, where stale updates
    shrink the covariance without new information (False: only fresh poses allow a grasp)."""

    def validate(self) -> None:
        if self.fresh_s < 0.0:
            raise ValueError("fresh_s must be >= 0")
        _positive("max_pos_sigma3", self.max_pos_sigma3)
        _positive("max_rot_sigma3_deg", self.max_rot_sigma3_deg)

    @property
    def max_rot_sigma3_rad(self) -> float:
        """``max_rot_sigma3_deg`` in rad."""
        return math.radians(self.max_rot_sigma3_deg)


@dataclass(frozen=True)
class EKFConfig:
    """The whole ``ekf.toml``."""

    version: int
    """Schema version, must equal :data:`EKF_CONFIG_VERSION`."""
    noise: NoiseConfig
    init: InitConfig
    gating: GatingConfig
    loss: LossConfig
    adaptive: AdaptiveConfig
    grasp_guard: GraspGuardConfig


def load_ekf_config(path: str | Path | None = None) -> EKFConfig:
    """Load and validate an EKF config (the built-in ``karl/config/ekf.toml`` when ``path`` is None).

    Raises :class:`~karl.errors.ConfigError` on a missing file, wrong version, unknown or missing
    keys, or out-of-range values.
    """
    p = builtin_path("ekf") if path is None else Path(path)
    data = read_toml(p)
    check_version(data, EKF_CONFIG_VERSION, str(p))
    return from_dict(EKFConfig, data, str(p))
