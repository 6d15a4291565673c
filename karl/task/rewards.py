"""The eight KARL reward terms as named, vectorised functions, and the weighted sum.

Every term maps a :class:`RewardInputs` of N envs to an (N,) float array.  Total reward
at curriculum stage *i*::

    R = w_grasp R_grasp + w_dist R_dist + w_dist_over R_dist_over + w_align R_align
        + w_collision R_collision + w_view R_view + w_gripper_penalty R_gripper_penalty
        + w_move R_move

(KARL §IV-C; the paper writes the grasp weight as 1 and the others as λ's.)  The
weights per stage live in the curriculum config.  No dt factor is applied: each term is
a per-control-step quantity, so changing the control rate (stage 4 runs at 20 Hz) changes
how much per-step terms accumulate, which the stage weights account for.

Shaping follows the pitfall noted in the reference facts: distance and alignment are
rewarded as *progress* (differences of a potential), so hovering near the grasp earns
nothing and the success bonus dominates.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields

import numpy as np

from karl.errors import ConfigError

TERM_NAMES = ("grasp", "dist", "dist_over", "align", "collision", "view", "gripper_penalty", "move")


@dataclass
class RewardInputs:
    """Per-env quantities the reward terms read (N envs).

    Attributes:
        dist: (N,) mean distance (m) between gripper keypoints and grasp keypoints now.
        dist_prev: (N,) the same at the previous step.
        rot_err: (N,) rotation (rad) between TCP and grasp frame, min over the 180° flip.
        rot_err_prev: (N,) the same at the previous step.
        collision: (N,) bool, a robot contact with the table, obstacles, itself or the object
            (other than the finger pads) this step.
        visible: (N,) bool, object in the camera's view.
        closed: (N,) bool, the gripper was commanded to close this step.
        close_ok: (N,) bool, that closure happened within the grasp tolerance.
        grasp_success: (N,) bool, the closure held the object.
        qvel: (N, 6) joint speeds (rad/s).
    """

    dist: np.ndarray
    dist_prev: np.ndarray
    rot_err: np.ndarray
    rot_err_prev: np.ndarray
    collision: np.ndarray
    visible: np.ndarray
    closed: np.ndarray
    close_ok: np.ndarray
    grasp_success: np.ndarray
    qvel: np.ndarray


@dataclass(frozen=True)
class RewardParams:
    """Kernel widths and thresholds of the terms (m, rad)."""

    dist_scale: float = 5.0  # φ(d) = 1 − tanh(dist_scale · d)
    dist_over: float = 0.35  # beyond this keypoint distance R_dist_over = −1
    align_scale: float = 2.0  # ψ = φ(d) · (1 − tanh(align_scale · rot_err))
    move_near: float = 0.12  # R_move applies within this distance (m)


def _phi(d: np.ndarray, p: RewardParams) -> np.ndarray:
    return 1.0 - np.tanh(p.dist_scale * d)


def r_grasp(x: RewardInputs, p: RewardParams) -> np.ndarray:
    """+1 on the step a closure holds the object (successful grasp)."""
    return x.grasp_success.astype(float)


def r_dist(x: RewardInputs, p: RewardParams) -> np.ndarray:
    """Distance reduction: φ(d_t) − φ(d_{t−1}), φ(d) = 1 − tanh(k d); positive when approaching."""
    return _phi(x.dist, p) - _phi(x.dist_prev, p)


def r_dist_over(x: RewardInputs, p: RewardParams) -> np.ndarray:
    """Not staying overly distant: −1 while the keypoint distance exceeds ``dist_over``."""
    return -(x.dist > p.dist_over).astype(float)


def r_align(x: RewardInputs, p: RewardParams) -> np.ndarray:
    """Gripper alignment progress: ψ_t − ψ_{t−1}, ψ = φ(d)·(1 − tanh(a·rot_err)).

    Alignment counts more the closer the gripper is, as in EARL's approach-angle terms.
    """
    psi = _phi(x.dist, p) * (1.0 - np.tanh(p.align_scale * x.rot_err))
    psi_prev = _phi(x.dist_prev, p) * (1.0 - np.tanh(p.align_scale * x.rot_err_prev))
    return psi - psi_prev


def r_collision(x: RewardInputs, p: RewardParams) -> np.ndarray:
    """Collision avoidance: −1 on a step with a robot collision."""
    return -x.collision.astype(float)


def r_view(x: RewardInputs, p: RewardParams) -> np.ndarray:
    """Object visibility: −1 on a step with the object out of view."""
    return -(~x.visible).astype(float)


def r_gripper_penalty(x: RewardInputs, p: RewardParams) -> np.ndarray:
    """Premature gripper closure: −1 when closing outside the grasp tolerance."""
    return -(x.closed & ~x.close_ok).astype(float)


def r_move(x: RewardInputs, p: RewardParams) -> np.ndarray:
    """Stable gripping: −mean(q̇²) (rad²/s²) while near the grasp, so the arm is still at closure."""
    near = x.dist < p.move_near
    return -(near * np.mean(x.qvel**2, axis=1))


TERMS: dict[str, Callable[[RewardInputs, RewardParams], np.ndarray]] = {
    "grasp": r_grasp,
    "dist": r_dist,
    "dist_over": r_dist_over,
    "align": r_align,
    "collision": r_collision,
    "view": r_view,
    "gripper_penalty": r_gripper_penalty,
    "move": r_move,
}


@dataclass(frozen=True)
class RewardWeights:
    """One weight per term; every term must be given (zero disables it)."""

    grasp: float
    dist: float
    dist_over: float
    align: float
    collision: float
    view: float
    gripper_penalty: float
    move: float

    def validate(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not np.isfinite(v):
                raise ConfigError(f"reward weight {f.name} must be finite (got {v})")

    def as_dict(self) -> dict[str, float]:
        return {n: getattr(self, n) for n in TERM_NAMES}


class RewardTable:
    """Sums ``w · term`` over the non-zero weights and keeps each weighted term for logging."""

    def __init__(self, weights: RewardWeights, params: RewardParams | None = None) -> None:
        self.weights = weights
        self.params = params or RewardParams()
        self._active = [(n, w, TERMS[n]) for n, w in weights.as_dict().items() if w != 0.0]

    def __call__(self, x: RewardInputs) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Return the total (N,) and the weighted terms ``{name: (N,)}`` (all eight names)."""
        n = x.dist.shape[0]
        total = np.zeros(n)
        parts = {name: np.zeros(n) for name in TERM_NAMES}
        for name, w, fn in self._active:
            v = w * fn(x, self.params)
            parts[name] = v
            total += v
        return total, parts


#: Weights of the final KARL stage, used when no curriculum stage is given.
DEFAULT_WEIGHTS = RewardWeights(
    grasp=30.0, dist=10.0, dist_over=0.05, align=4.0, collision=1.0, view=0.05, gripper_penalty=1.0, move=0.05
)
