"""Single error-state EKF over one object's pose and twist in the world frame.

State layout, process and measurement models: :mod:`karl.estimation.model`.  In short, the nominal
state is ``x = [p_world_obj (3) m, q_world_obj (4) wxyz, v_world (3) m/s, w_world (3) rad/s]``; the
covariance ``P`` (12×12) lives on the error state ``[δp, δθ, δv, δω]`` with ``q_true = exp(δθ) ⊗ q``.

One control step::

    ekf.predict(dt)                          # prior:     x⁻ = f(x),  P⁻ = F P Fᵀ + Q
    ekf.update(T_world_obj)                  # posterior: gated, Joseph form, re-centred
    ekf.update(None)                         # mask lost: predict-only or last-observation (config)

The hot path avoids scipy ``Rotation`` objects and filterpy's generic machinery: the quaternion
algebra is written on Python floats (same maths as :mod:`karl.geometry`, cross-checked in the
tests), the 12×12 algebra is plain numpy with closed-form Jacobians.  The linear-algebra part is
cross-checked against ``filterpy.kalman.ExtendedKalmanFilter`` in ``tests/test_estimation_ekf.py``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg.lapack import dposv as _dposv

from karl.errors import KarlError
from karl.estimation.config import EKFConfig, load_ekf_config
from karl.estimation.model import (
    DIM_DX,
    SMALL_ANGLE,
    STATUS_ACCEPTED,
    STATUS_GATED,
    STATUS_INVALID,
    STATUS_NAMES,
    STATUS_NONE,
    STATUS_REINIT,
    STATUS_STALE,
    clamp_to_box,
    decay_excess_speed,
    gate_threshold,
    initial_covariance,
    measurement_noise_diag,
    process_noise,
)
from karl.geometry import make_T, mat_to_quat, quat_normalize

FloatArray = NDArray[np.float64]

#: Error-state indices of the translational (δp, δv) and rotational (δθ, δω) blocks.
_IDX_LIN = np.r_[0:3, 6:9]
_IDX_ANG = np.r_[3:6, 9:12]
_ONE_ROW = np.ones(1, dtype=bool)  # the row mask of the single filter for the coasting prior (karl.estimation.model)


class EstimatorStateError(KarlError):
    """The filter was used before it was initialised, or with malformed inputs."""


# ----------------------------------------------------------------------------------------------
# Scalar SO(3) helpers on Python floats (the single filter's hot path).  Same conventions as
# karl.geometry: quaternions (w, x, y, z), Hamilton product, rotation vectors in rad.
# ----------------------------------------------------------------------------------------------


def _qmul(aw, ax, ay, az, bw, bx, by, bz):
    """Hamilton product a ⊗ b."""
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _exp(x, y, z):
    """Rotation vector (rad) -> unit quaternion."""
    t = math.sqrt(x * x + y * y + z * z)
    if t < SMALL_ANGLE:
        k = 0.5 - t * t / 48.0
    else:
        k = math.sin(0.5 * t) / t
    return math.cos(0.5 * t), k * x, k * y, k * z


def _log(w, x, y, z):
    """Unit quaternion -> rotation vector (rad) with angle in [0, π]; q and −q give the same."""
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-12:
        k = 2.0 / w
    else:
        k = 2.0 * math.atan2(s, w) / s
    return k * x, k * y, k * z


def _rot_jl_rows(x, y, z, dt):
    """``R(φ)`` and ``dt · J_l(φ)`` for ``φ = (x, y, z)``, as two 3×3 nested lists."""
    t2 = x * x + y * y + z * z
    t = math.sqrt(t2)
    if t < SMALL_ANGLE:
        A = 1.0 - t2 / 6.0
        B = 0.5 - t2 / 24.0
        C = 1.0 / 6.0 - t2 / 120.0
    else:
        s, c = math.sin(t), math.cos(t)
        A = s / t
        B = (1.0 - c) / t2
        C = (t - s) / (t2 * t)
    # K = [φ]×,  K² = φφᵀ − θ² I
    xx, yy, zz, xy, xz, yz = x * x - t2, y * y - t2, z * z - t2, x * y, x * z, y * z
    R = [
        [1.0 + B * xx, -A * z + B * xy, A * y + B * xz],
        [A * z + B * xy, 1.0 + B * yy, -A * x + B * yz],
        [-A * y + B * xz, A * x + B * yz, 1.0 + B * zz],
    ]
    J = [
        [dt * (1.0 + C * xx), dt * (-B * z + C * xy), dt * (B * y + C * xz)],
        [dt * (B * z + C * xy), dt * (1.0 + C * yy), dt * (-B * x + C * yz)],
        [dt * (-B * y + C * xz), dt * (B * x + C * yz), dt * (1.0 + C * zz)],
    ]
    return R, J


def pose_measurement(T_world_obj: ArrayLike | None) -> tuple[NDArray | None, NDArray | None]:
    """Split a measured pose (4, 4) into (p (3,), q (4,)); None stays None, non-finite → NaN."""
    if T_world_obj is None:
        return None, None
    T = np.asarray(T_world_obj, dtype=float)
    if T.shape != (4, 4):
        raise EstimatorStateError(f"T_world_obj must be (4, 4), got {T.shape}")
    if not np.isfinite(T).all():
        return np.full(3, np.nan), np.full(4, np.nan)
    return T[:3, 3], mat_to_quat(T[:3, :3])


class PoseEKF:
    """Error-state EKF for one object: pose ``T_world_obj`` and twist, world frame (fixed Q).

    :param cfg: filter config (the built-in ``karl/config/ekf.toml`` when None).  This class is
        always the fixed-Q filter; ``cfg.adaptive`` is ignored here (the IMM variant is
        :class:`~karl.estimation.filters.AdaptivePoseEKF`; :func:`~karl.estimation.filters.make_pose_filter`
        picks by config).

    Attributes (shapes fixed; math names as in filterpy):

    * ``x`` (13,): nominal state ``[p_world_obj m, q_world_obj wxyz, v_world m/s, w_world rad/s]``.
    * ``P`` (12, 12): error-state covariance (m², rad², m²/s², rad²/s²).
    * ``R`` (6, 6): measurement noise, ``Q`` (12, 12): process noise of the last predict.
    * ``F`` (12, 12): error-state transition of the last predict.
    * ``y`` (6,), ``S`` (6, 6), ``K`` (12, 6), ``dx`` (12,): innovation, its covariance, gain and
      error-state correction of the last update (fresh or stale).
    * ``x_prior``/``P_prior``: after the last predict; ``x_post``/``P_post``: after the last update.
    * ``nis``: ``yᵀ S⁻¹ y`` of the last update; :attr:`mahalanobis` is its square root.
    * ``last_status``: one of the ``STATUS_*`` codes in :mod:`karl.estimation.model`.
    * ``time_since_update``: s since the last accepted fresh pose (inf before the first).
    """

    def __init__(self, cfg: EKFConfig | None = None) -> None:
        self.cfg = load_ekf_config() if cfg is None else cfg
        self.R = np.diag(measurement_noise_diag(self.cfg.noise))
        self._r_diag = measurement_noise_diag(self.cfg.noise)
        self._r_diag_stale = self._r_diag * self.cfg.loss.stale_r_scale
        self._R_stale = np.diag(self._r_diag_stale)
        self._P0 = initial_covariance(self.cfg.init)
        self._gate = gate_threshold(self.cfg)
        self._gate3 = gate_threshold(self.cfg, dof=3)
        self._P0_diag = np.diag(self._P0).copy()
        self._stale_mode = self.cfg.loss.mode == "last_observation"
        self._reinit_after = self.cfg.gating.reinit_after_rejections
        self._cache_dt: float | None = None
        self._eye = np.eye(DIM_DX)
        self.initialized = False
        self.x = np.r_[np.zeros(3), 1.0, np.zeros(9)]
        self.P = self._P0.copy()
        self.Q = np.zeros((DIM_DX, DIM_DX))
        self.F = np.eye(DIM_DX)
        self.y = np.zeros(6)
        self.S = np.zeros((6, 6))
        self.K = np.zeros((DIM_DX, 6))
        self.dx = np.zeros(DIM_DX)
        self.nis = float("nan")
        self.last_status = STATUS_NONE
        self.time_since_update = math.inf
        self.n_rejected = 0
        self._z_rej: list[float] | None = None  # last gated measurement of the current streak
        self._t_rej = math.inf  # s since it
        self._z_last: tuple[float, ...] | None = None
        #: Box (3,) m, world frame, the coasting mean is kept in (:meth:`set_bounds`); unbounded until set.
        self.lower = np.full(3, -np.inf)
        self.upper = np.full(3, np.inf)
        self._snapshot_prior()
        self._snapshot_post()

    # ------------------------------------------------------------------ set-up
    def reset(
        self,
        T_world_obj: ArrayLike | None = None,
        *,
        p_world_obj: ArrayLike | None = None,
        q_world_obj: ArrayLike | None = None,
        v_world: ArrayLike | None = None,
        w_world: ArrayLike | None = None,
        P: ArrayLike | None = None,
    ) -> None:
        """(Re)start at a pose: ``T_world_obj`` (4, 4), or ``p_world_obj`` (3,) m + ``q_world_obj`` (4,).

        Velocities default to zero (m/s, rad/s, world frame), ``P`` to the configured ``P0``.
        """
        if T_world_obj is not None:
            T = np.asarray(T_world_obj, dtype=float)
            if T.shape != (4, 4):
                raise EstimatorStateError(f"T_world_obj must be (4, 4), got {T.shape}")
            p = T[:3, 3]
            q = mat_to_quat(T[:3, :3])
        else:
            if p_world_obj is None or q_world_obj is None:
                raise EstimatorStateError("reset needs T_world_obj or both p_world_obj and q_world_obj")
            p = np.asarray(p_world_obj, dtype=float).reshape(3)
            q = quat_normalize(np.asarray(q_world_obj, dtype=float).reshape(4))
        if not (np.isfinite(p).all() and np.isfinite(q).all()):
            raise EstimatorStateError("reset pose must be finite")
        v = np.zeros(3) if v_world is None else np.asarray(v_world, dtype=float).reshape(3)
        w = np.zeros(3) if w_world is None else np.asarray(w_world, dtype=float).reshape(3)
        self.x = np.r_[p, q, v, w]
        self.P = self._P0.copy() if P is None else np.array(P, dtype=float).reshape(DIM_DX, DIM_DX)
        self.initialized = True
        self.time_since_update = 0.0
        self.n_rejected = 0
        self._z_rej, self._t_rej = None, math.inf
        self.last_status = STATUS_REINIT
        self._z_last = tuple(p.tolist()) + tuple(q.tolist())
        self._snapshot_prior()
        self._snapshot_post()

    def _snapshot_prior(self) -> None:
        self.x_prior = self.x.copy()
        self.P_prior = self.P

    def _snapshot_post(self) -> None:
        self.x_post = self.x.copy()
        self.P_post = self.P

    # ------------------------------------------------------------------ predict
    def _model_for(self, dt: float) -> None:
        if dt != self._cache_dt:
            self._cache_dt = dt
            self._Q_base = process_noise(dt, self.cfg.noise)
            F = np.eye(DIM_DX)
            F[0:3, 6:9] = dt * np.eye(3)
            self._F_base = F

    def set_bounds(self, lower: ArrayLike, upper: ArrayLike) -> None:
        """The box (3,) m, world frame, the object moves in: while coasting the predicted position is
        kept inside it (``[loss] bound_to_workspace``; no effect when False)."""
        lo, hi = np.asarray(lower, float).reshape(3), np.asarray(upper, float).reshape(3)
        if np.isnan(lo).any() or np.isnan(hi).any() or (lo > hi).any():
            raise EstimatorStateError("set_bounds needs lower <= upper (no NaN)")
        self.lower, self.upper = lo.copy(), hi.copy()

    def predict(self, dt: float) -> None:
        """Propagate by ``dt`` s with the constant-velocity model (prior).

        ``p ← p + v dt``, ``q ← exp(w dt) ⊗ q``;  ``P ← F P Fᵀ + Q``.  When no fresh pose was fused
        since the last prediction, the coasting prior of ``[loss]`` applies (:mod:`karl.estimation.model`).
        """
        if not self.initialized:
            raise EstimatorStateError("predict() before the filter was initialised (reset or first update)")
        if not (dt > 0.0 and math.isfinite(dt)):
            raise EstimatorStateError(f"dt must be positive and finite, got {dt!r}")
        self._model_for(dt)
        loss = self.cfg.loss
        coast = self.time_since_update > 0.0  # no fresh pose fused since the last prediction
        if coast:
            decay_excess_speed(self.x[None, 7:10], _ONE_ROW, loss.max_speed, loss.excess_speed_tau, float(dt))
        px, py, pz, qw, qx, qy, qz, vx, vy, vz, wx, wy, wz = self.x.tolist()
        # q ← exp(w dt) ⊗ q, renormalised
        ew, ex, ey, ez = _exp(wx * dt, wy * dt, wz * dt)
        qw, qx, qy, qz = _qmul(ew, ex, ey, ez, qw, qx, qy, qz)
        n = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        self.x = np.array(
            [px + vx * dt, py + vy * dt, pz + vz * dt, qw * n, qx * n, qy * n, qz * n, vx, vy, vz, wx, wy, wz]
        )
        # F: δθ' = R(w dt) δθ + dt J_l(w dt) δω,  δp' = δp + dt δv
        Rm, Jm = _rot_jl_rows(wx * dt, wy * dt, wz * dt, dt)
        F = self._F_base.copy()
        F[3:6, 3:6] = Rm
        F[3:6, 9:12] = Jm
        self.F = F
        self.Q = self._Q_base
        P = F @ self.P @ F.T + self.Q  # P⁻ = F P Fᵀ + Q
        self.P = 0.5 * (P + P.T)
        if coast and loss.bound_to_workspace:
            spread = clamp_to_box(self.x[None, 0:3], self.x[None, 7:10], _ONE_ROW, self.lower[None],
                                  self.upper[None], loss.wall_turn_back)
            if spread is not None:  # the stopped / turned-back spread, on every axis as the batched filter adds it
                dpp, dpv, dvv = spread[0]
                eye = np.eye(3)
                self.P[0:3, 0:3] += dpp * eye
                self.P[0:3, 6:9] += dpv * eye
                self.P[6:9, 0:3] += dpv * eye
                self.P[6:9, 6:9] += dvv * eye
        self.time_since_update += dt
        self._t_rej += dt
        self._snapshot_prior()

    # ------------------------------------------------------------------ update
    def update(self, T_world_obj: ArrayLike | None) -> bool:
        """Fuse a perceived pose ``T_world_obj`` (4, 4), or ``None`` when the mask is lost.

        Returns True when a fresh measurement was accepted (or (re)initialised the filter).  With
        ``None`` (or a non-finite pose) the filter predicts only, or in ``last_observation`` mode
        re-uses the last accepted pose (R scaled by ``loss.stale_r_scale``); neither resets
        :attr:`time_since_update`.
        """
        return self.update_pq(*pose_measurement(T_world_obj))

    def update_pq(self, p_world_obj: ArrayLike | None, q_world_obj: ArrayLike | None) -> bool:
        """Like :meth:`update` with position ``p_world_obj`` (3,) m and quaternion ``q_world_obj`` (4,) wxyz.

        The quaternion need not be exactly unit (it is normalised); ``q`` and ``−q`` are the same
        measurement.  Any NaN/inf or a zero quaternion makes it invalid (treated as no measurement).
        """
        invalid = False
        if p_world_obj is None or q_world_obj is None:
            z = None
        else:
            lp = np.asarray(p_world_obj, dtype=float).tolist()
            lq = np.asarray(q_world_obj, dtype=float).tolist()
            if len(lp) != 3 or len(lq) != 4:
                raise EstimatorStateError("p_world_obj must have 3 and q_world_obj 4 elements")
            z = lp + lq
            nq = math.sqrt(lq[0] ** 2 + lq[1] ** 2 + lq[2] ** 2 + lq[3] ** 2)
            if not (all(map(math.isfinite, z)) and math.isfinite(nq) and nq > 1e-6):
                z = None
                invalid = True
            else:
                z = lp + [c / nq for c in lq]
        if z is None:
            if self.initialized and self._stale_mode and self._z_last is not None:
                self._fuse(self._z_last, stale=True)
                if self.last_status == STATUS_ACCEPTED:
                    self.last_status = STATUS_STALE
                elif self.last_status == STATUS_GATED:
                    self.last_status = STATUS_NONE
            else:
                self.last_status = STATUS_NONE
                self._snapshot_post()
            if invalid:
                self.last_status = STATUS_INVALID
            return False
        if not self.initialized:
            self.reset(p_world_obj=z[:3], q_world_obj=z[3:])
            return True
        self._fuse(z, stale=False)
        st = self.last_status
        if st == STATUS_ACCEPTED:
            self.time_since_update = 0.0
            self.n_rejected = 0
            self._z_last = tuple(z)
        elif st == STATUS_GATED:
            self.n_rejected += 1
            if self._reinit_after and self.n_rejected > self._reinit_after:
                self._reinit_blocks(z)
                return True
            self._z_rej, self._t_rej = z, 0.0
        return st == STATUS_ACCEPTED

    def _reinit_blocks(self, z) -> None:
        """Re-initialise at measurement ``z`` after persistent gate failures, block-wise.

        The translational block ``(p, v)`` is restarted when the position residual alone fails its
        χ²(3) gate, the rotational block ``(q, w)`` when the rotation residual does (both when
        neither fails alone): the nominal pose part is set to the measurement, the block's rows and
        columns of P to ``P0``.  The block's velocity is initiated from two points, the previous
        rejected measurement of the streak and this one (``(z − z_prev) / Δt``, and
        ``log(q ⊗ q_prev⁻¹) / Δt``): an object faster than the velocity prior would otherwise be
        re-initialised at rest and gated again forever.
        """
        y, S = self.y, self.S
        d2p = float(y[:3] @ np.linalg.solve(S[:3, :3], y[:3]))
        d2r = float(y[3:] @ np.linalg.solve(S[3:, 3:], y[3:]))
        bad_p, bad_r = not d2p <= self._gate3, not d2r <= self._gate3
        if not (bad_p or bad_r):
            bad_p = bad_r = True
        x = self.x.copy()
        P = self.P.copy()
        zr, tr = self._z_rej, self._t_rej
        two_point = zr is not None and 0.0 < tr < math.inf
        for bad, sl_pose, idx in ((bad_p, slice(0, 3), _IDX_LIN), (bad_r, slice(3, 7), _IDX_ANG)):
            if bad:
                x[sl_pose] = z[0:3] if sl_pose.start == 0 else z[3:7]
                if two_point and sl_pose.start == 0:
                    x[7:10] = [(z[i] - zr[i]) / tr for i in range(3)]
                elif two_point:
                    r = _log(*_qmul(z[3], z[4], z[5], z[6], zr[3], -zr[4], -zr[5], -zr[6]))
                    x[10:13] = [c / tr for c in r]
                P[idx, :] = 0.0
                P[:, idx] = 0.0
                P[idx, idx] = self._P0_diag[idx]
        self.x, self.P = x, P
        self.time_since_update = 0.0
        self.n_rejected = 0
        self._z_rej, self._t_rej = None, math.inf
        self.last_status = STATUS_REINIT
        self._z_last = tuple(z)
        self._snapshot_post()

    def _fuse(self, z, stale: bool) -> None:
        """Gate and fuse ``z = [p (3), q (4, unit)]``; sets ``last_status`` to ACCEPTED or GATED."""
        px, py, pz, qw, qx, qy, qz = self.x[:7].tolist()
        # residual y = [p_meas − p, log(q_meas ⊗ q⁻¹)]   (q⁻¹ = conjugate)
        dw, dxq, dyq, dzq = _qmul(z[3], z[4], z[5], z[6], qw, -qx, -qy, -qz)
        rx, ry, rz = _log(dw, dxq, dyq, dzq)
        y = np.array([z[0] - px, z[1] - py, z[2] - pz, rx, ry, rz])
        P = self.P
        r_diag = self._r_diag_stale if stale else self._r_diag
        R = self._R_stale if stale else self.R
        S = P[:6, :6] + R  # S = H P Hᵀ + R, H = [I₆ 0]
        B = np.empty((6, DIM_DX + 1))
        B[:, :DIM_DX] = P[:6]
        B[:, DIM_DX] = y
        _, X, info = _dposv(S, B)  # Cholesky solve: [S⁻¹ H P | S⁻¹ y]
        d2 = float(y @ X[:, DIM_DX]) if info == 0 else math.nan  # Mahalanobis² yᵀ S⁻¹ y
        self.y, self.S, self.nis = y, S, d2
        if not (d2 <= self._gate):  # also rejects NaN
            self.last_status = STATUS_GATED
            self._snapshot_post()
            return
        Kt = X[:, :DIM_DX]  # Kᵀ = S⁻¹ H P  (6, 12)
        K = Kt.T  # K = P Hᵀ S⁻¹   (12, 6)
        dx = Kt.T @ y  # δx = K y
        # Joseph form P⁺ = (I − K H) P (I − K H)ᵀ + K R Kᵀ, valid for any K; with H = [I₆ 0] and
        # diagonal R:  M = (I − K H) P = P − K P[:6],  P⁺ = M − (M[:, :6] − K R) Kᵀ
        M = P - K @ P[:6]
        P = M - (M[:, :6] - K * r_diag) @ Kt
        # re-centre: q ← exp(δθ) ⊗ q, and the reset Jacobian G = I + ½[δθ]× on the δθ block
        ax, ay, az = (0.5 * dx[3:6]).tolist()
        G = np.array([[1.0, -az, ay], [az, 1.0, -ax], [-ay, ax, 1.0]])
        P[3:6] = G @ P[3:6]
        P[:, 3:6] = P[:, 3:6] @ G.T
        self.P = 0.5 * (P + P.T)
        d = dx.tolist()
        ew, ex, ey, ez = _exp(d[3], d[4], d[5])
        nw, nx, ny, nz = _qmul(ew, ex, ey, ez, qw, qx, qy, qz)
        n = 1.0 / math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
        x = self.x
        self.x = np.array(
            [
                px + d[0], py + d[1], pz + d[2],
                nw * n, nx * n, ny * n, nz * n,
                x[7] + d[6], x[8] + d[7], x[9] + d[8],
                x[10] + d[9], x[11] + d[10], x[12] + d[11],
            ]
        )
        self.K, self.dx = K, dx
        self.last_status = STATUS_ACCEPTED
        self._snapshot_post()

    def step(self, dt: float, T_world_obj: ArrayLike | None) -> bool:
        """``predict(dt)`` then ``update(T_world_obj)``; an uninitialised filter only initialises."""
        if not self.initialized:
            return self.update(T_world_obj)
        self.predict(dt)
        return self.update(T_world_obj)

    # ------------------------------------------------------------------ queries
    def mahalanobis_pq(self, p_world_obj: ArrayLike, q_world_obj: ArrayLike) -> float:
        """Mahalanobis distance (1) of a candidate pose from the current belief, without fusing it.

        Uses ``S = P[:6, :6] + R``; e.g. to gate a re-registration hypothesis.
        """
        p = np.asarray(p_world_obj, dtype=float).reshape(3)
        q = quat_normalize(np.asarray(q_world_obj, dtype=float).reshape(4)).tolist()
        qw, qx, qy, qz = self.x[3:7].tolist()
        r = _log(*_qmul(q[0], q[1], q[2], q[3], qw, -qx, -qy, -qz))
        y = np.r_[p - self.x[:3], r]
        return float(math.sqrt(max(y @ np.linalg.solve(self.P[:6, :6] + self.R, y), 0.0)))

    @property
    def mahalanobis(self) -> float:
        """Mahalanobis distance ``sqrt(yᵀ S⁻¹ y)`` of the last update's innovation (1)."""
        return math.sqrt(self.nis) if self.nis >= 0.0 else float("nan")

    @property
    def status_name(self) -> str:
        """Readable :attr:`last_status`."""
        return STATUS_NAMES[self.last_status]

    @property
    def p_world_obj(self) -> FloatArray:
        """Mean position (3,), m, world."""
        return self.x[0:3].copy()

    @property
    def q_world_obj(self) -> FloatArray:
        """Mean orientation world←obj (4,), unit wxyz."""
        return self.x[3:7].copy()

    @property
    def v_world(self) -> FloatArray:
        """Mean linear velocity (3,), m/s, world."""
        return self.x[7:10].copy()

    @property
    def w_world(self) -> FloatArray:
        """Mean angular velocity (3,), rad/s, world."""
        return self.x[10:13].copy()

    @property
    def T_world_obj(self) -> FloatArray:
        """Mean pose (4, 4)."""
        return make_T(self.x[0:3], self.x[3:7])

    @property
    def pos_sigma3(self) -> float:
        """3σ position radius along the worst axis, ``3 sqrt(λmax(P_pp))``, m."""
        return float(3.0 * math.sqrt(max(np.linalg.eigvalsh(self.P[0:3, 0:3])[-1], 0.0)))

    @property
    def rot_sigma3(self) -> float:
        """3σ rotation bound along the worst axis, ``3 sqrt(λmax(P_θθ))``, rad."""
        return float(3.0 * math.sqrt(max(np.linalg.eigvalsh(self.P[3:6, 3:6])[-1], 0.0)))

    @property
    def is_lost(self) -> bool:
        """True when :attr:`pos_sigma3` exceeds ``loss.lost_pos_sigma3`` (or before initialisation)."""
        return (not self.initialized) or self.pos_sigma3 > self.cfg.loss.lost_pos_sigma3

    def grasp_allowed(self) -> bool:
        """Premature-grasp guard (:func:`karl.estimation.gating.grasp_allowed`); False if uninitialised."""
        from karl.estimation.gating import grasp_allowed_for

        return bool(self.initialized and grasp_allowed_for(self))

    def sample(self, n: int, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
        """Draw ``n`` poses from the belief: ``p_world_obj`` (n, 3) m and ``q_world_obj`` (n, 4) wxyz.

        ``δx ~ N(0, P)``; ``p = p̂ + δp``, ``q = exp(δθ) ⊗ q̂``.
        """
        from karl.geometry import quat_mul, rotvec_to_quat

        L = np.linalg.cholesky(self.P[:6, :6] + 1e-18 * np.eye(6))
        e = rng.standard_normal((n, 6)) @ L.T
        p = self.x[0:3] + e[:, 0:3]
        q = quat_mul(rotvec_to_quat(e[:, 3:6]), self.x[3:7])
        return p, q
