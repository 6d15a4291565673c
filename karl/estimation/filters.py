"""Single-env access to the adaptive (IMM) filter and a factory that picks the variant by config."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from karl.estimation.batched import BatchedPoseEKF
from karl.estimation.config import EKFConfig, load_ekf_config
from karl.estimation.ekf import EstimatorStateError, PoseEKF, pose_measurement
from karl.estimation.gating import grasp_allowed_for
from karl.estimation.model import STATUS_NAMES
from karl.geometry import make_T

FloatArray = NDArray[np.float64]


class AdaptivePoseEKF:
    """The two-model IMM of :mod:`karl.estimation.adaptive` for one object, with :class:`PoseEKF`'s API.

    A thin facade over :class:`BatchedPoseEKF` with ``n = 1`` (so it is the batched code, not a
    second implementation); slower than :class:`PoseEKF` (numpy overhead of the batched path).
    Properties are the moment-matched belief; ``mode_probs`` (2,) = P(smooth), P(manoeuvre).
    """

    def __init__(self, cfg: EKFConfig | None = None) -> None:
        self.cfg = load_ekf_config() if cfg is None else cfg
        self._b = BatchedPoseEKF(1, self.cfg, adaptive=True)

    @property
    def initialized(self) -> bool:
        """Whether a pose has initialised the filter."""
        return bool(self._b.initialized[0])

    def reset(self, T_world_obj: ArrayLike | None = None, *, p_world_obj: ArrayLike | None = None,
              q_world_obj: ArrayLike | None = None, v_world: ArrayLike | None = None,
              w_world: ArrayLike | None = None) -> None:
        """(Re)start at ``T_world_obj`` (4, 4) or ``p_world_obj`` (3,) m + ``q_world_obj`` (4,) wxyz."""
        if T_world_obj is not None:
            T_world_obj = np.asarray(T_world_obj, dtype=float)[None]
        def one(a):
            return None if a is None else np.asarray(a, dtype=float)[None]
        self._b.reset([0], T_world_obj, p_world_obj=one(p_world_obj), q_world_obj=one(q_world_obj),
                      v_world=one(v_world), w_world=one(w_world))

    def set_bounds(self, lower: ArrayLike, upper: ArrayLike) -> None:
        """The box (3,) m, world frame, the coasting mean is kept in (:meth:`PoseEKF.set_bounds`)."""
        self._b.set_bounds(None, np.asarray(lower, float).reshape(1, 3), np.asarray(upper, float).reshape(1, 3))

    def predict(self, dt: float) -> None:
        """Propagate by ``dt`` s (IMM mixing, then both models)."""
        if not self.initialized:
            raise EstimatorStateError("predict() before the filter was initialised (reset or first update)")
        self._b.predict(dt)

    def update_pq(self, p_world_obj: ArrayLike | None, q_world_obj: ArrayLike | None) -> bool:
        """Fuse ``p_world_obj`` (3,) m, ``q_world_obj`` (4,) wxyz, or None when the mask is lost."""
        if p_world_obj is None or q_world_obj is None:
            return bool(self._b.update(None, None)[0])
        p = np.asarray(p_world_obj, dtype=float).reshape(1, 3)
        q = np.asarray(q_world_obj, dtype=float).reshape(1, 4)
        return bool(self._b.update(p, q)[0])

    def update(self, T_world_obj: ArrayLike | None) -> bool:
        """Fuse a perceived pose ``T_world_obj`` (4, 4), or ``None`` when the mask is lost."""
        return self.update_pq(*pose_measurement(T_world_obj))

    def step(self, dt: float, T_world_obj: ArrayLike | None) -> bool:
        """``predict(dt)`` then ``update(T_world_obj)``; an uninitialised filter only initialises."""
        if not self.initialized:
            return self.update(T_world_obj)
        self.predict(dt)
        return self.update(T_world_obj)

    p_world_obj = property(lambda self: self._b.p[0].copy(), doc="Mean position (3,), m, world.")
    q_world_obj = property(lambda self: self._b.q[0].copy(), doc="Mean orientation (4,), wxyz.")
    v_world = property(lambda self: self._b.v[0].copy(), doc="Mean linear velocity (3,), m/s.")
    w_world = property(lambda self: self._b.w[0].copy(), doc="Mean angular velocity (3,), rad/s.")
    P = property(lambda self: self._b.P[0].copy(), doc="Error-state covariance (12, 12) of the mixture.")
    T_world_obj = property(lambda self: make_T(self._b.p[0], self._b.q[0]), doc="Mean pose (4, 4).")
    pos_sigma3 = property(lambda self: float(self._b.pos_sigma3[0]), doc="3σ position radius, m.")
    rot_sigma3 = property(lambda self: float(self._b.rot_sigma3[0]), doc="3σ rotation bound, rad.")
    time_since_update = property(lambda self: float(self._b.time_since_update[0]),
                                 doc="s since the last accepted fresh pose.")
    mode_probs = property(lambda self: self._b.mode_probs[0].copy(), doc="(2,) P(smooth), P(manoeuvre).")
    last_status = property(lambda self: int(self._b.status[0]), doc="``STATUS_*`` code of the last update.")
    status_name = property(lambda self: STATUS_NAMES[int(self._b.status[0])], doc="Readable last status.")
    mahalanobis = property(lambda self: float(self._b.mahalanobis[0]),
                           doc="sqrt(yᵀS⁻¹y) of the last update (smallest over the models).")
    is_lost = property(lambda self: bool(self._b.is_lost[0]), doc="3σ position radius above the lost bound.")

    def grasp_allowed(self) -> bool:
        """Premature-grasp guard (:func:`karl.estimation.gating.grasp_allowed`); False if uninitialised."""
        return bool(self.initialized and grasp_allowed_for(self))

    def sample(self, n: int, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
        """``n`` poses from the belief: ``p_world_obj`` (n, 3) m, ``q_world_obj`` (n, 4)."""
        p, q = self._b.sample(n, rng)
        return p[0], q[0]


def make_pose_filter(cfg: EKFConfig | None = None) -> PoseEKF | AdaptivePoseEKF:
    """The single-env filter the config asks for: :class:`AdaptivePoseEKF` when
    ``cfg.adaptive.enabled``, else the fixed :class:`PoseEKF`."""
    cfg = load_ekf_config() if cfg is None else cfg
    return AdaptivePoseEKF(cfg) if cfg.adaptive.enabled else PoseEKF(cfg)
