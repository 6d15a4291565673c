"""Batched error-state EKF: N independent object-pose filters as (N, ...) arrays.

Same model, gating, loss handling and re-initialisation as :class:`~karl.estimation.ekf.PoseEKF`
(numerically equal to it, see ``tests/test_estimation_batched.py``), with no per-env Python objects:
each step is a fixed number of vectorised numpy operations.

Structure used for speed (exact, not an approximation): F, Q, H, R and the reset Jacobian never
couple the translational pair ``(δp, δv)`` with the rotational pair ``(δθ, δω)``, so the 12×12
covariance stays block-diagonal.  The translational block is moreover isotropic, ``C ⊗ I₃`` with a
per-env 2×2 ``C = [[var_p, cov_pv], [cov_pv, var_v]]``, because P0, Q and R are isotropic and all
three axes are updated together; it is stored as three numbers per env and updated in closed form
(Joseph form included).  The rotational block (its F contains ``R(w dt)``) is a full 6×6,
``(N, 6, 6)``, with closed-form 3×3 innovation inverses.  Invalid or missing
measurements are per env (``valid`` mask or NaN); those envs are left untouched by the update
(or re-use their last observation in ``last_observation`` mode).

With ``adaptive`` (default: ``cfg.adaptive.enabled``) every env runs the two-model IMM of
:mod:`karl.estimation.adaptive`; the model states are stacked model-major in ``(M·N, ...)``
arrays (row ``j·N + e`` = model j of env e) so that both models share one vectorised pass, and the
public ``p``/``q``/``v``/``w``/``P`` are the moment-matched combination.

Shapes: ``p`` (N, 3) m = ``p_world_obj``, ``q`` (N, 4) wxyz world←obj, ``v`` (N, 3) m/s world,
``w`` (N, 3) rad/s world, ``P`` (N, 12, 12) on the error state ``[δp, δθ, δv, δω]``.
"""

from __future__ import annotations

import numpy as np
from filterpy.common import Q_continuous_white_noise
from numpy.typing import ArrayLike, NDArray

from karl.estimation.adaptive import (
    imm_combine,
    imm_mix,
    initial_probs,
    model_densities,
    transition_matrix,
    update_mode_probs,
)
from karl.estimation.config import EKFConfig, load_ekf_config
from karl.estimation.ekf import EstimatorStateError
from karl.estimation.gating import (
    grasp_allowed, grasp_allowed_for, stale_covariance_trusted, valid_pose_measurements,
)
from karl.estimation.kernels import correct_rows, innovation_rows, predict_rows
from karl.estimation.model import (
    DIM_DX,
    STATUS_ACCEPTED,
    STATUS_GATED,
    STATUS_INVALID,
    STATUS_NONE,
    STATUS_REINIT,
    STATUS_STALE,
    clamp_to_box,
    decay_excess_speed,
    gate_threshold,
    initial_covariance,
    measurement_noise_diag,
)
from karl.geometry import (
    quat_conj,
    quat_mul,
    quat_normalize,
    quat_to_rotvec,
    rotvec_to_quat,
)
from karl.geometry.jit import make_T_batch, mat_to_quat_batch

FloatArray = NDArray[np.float64]

_LOG_2PI = float(np.log(2.0 * np.pi))
_IDX_LIN = [0, 1, 2, 6, 7, 8]
_IDX_ANG = [3, 4, 5, 9, 10, 11]


class BatchedPoseEKF:
    """N error-state pose EKFs (or two-model IMMs) in arrays.

    :param n: number of envs.
    :param cfg: filter config (built-in ``ekf.toml`` when None).
    :param adaptive: run the IMM variant; None follows ``cfg.adaptive.enabled``.

    All envs start uninitialised; :meth:`reset` or the first valid measurement initialises one.
    Per-env arrays: ``initialized`` (N,) bool, ``time_since_update`` (N,) s since the last accepted
    fresh pose, ``nis`` (N,) ``yᵀS⁻¹y`` of this step's update (the smallest over the models),
    ``status`` (N,) int8 (``STATUS_*`` of :mod:`karl.estimation.model`), ``n_rejected`` (N,)
    consecutive gated measurements, ``mode_probs`` (N, M) IMM mode probabilities (smooth,
    manoeuvre); M = 1 for the fixed filter.  Covariances: :attr:`P` (N, 12, 12) assembled on
    access from ``C_lin`` (N, 3) and ``P_ang`` (N, 6, 6) (module docstring).
    """

    def __init__(self, n: int, cfg: EKFConfig | None = None, *, adaptive: bool | None = None) -> None:
        if n < 1:
            raise EstimatorStateError(f"n must be >= 1, got {n}")
        self.n = N = int(n)
        self.cfg = load_ekf_config() if cfg is None else cfg
        self.adaptive = self.cfg.adaptive.enabled if adaptive is None else bool(adaptive)
        self.M = M = 2 if self.adaptive else 1
        r = measurement_noise_diag(self.cfg.noise)
        self._r_p, self._r_th = float(r[0]), float(r[3])  # m², rad²
        self._stale_scale = self.cfg.loss.stale_r_scale
        P0 = initial_covariance(self.cfg.init)
        self._C0 = np.array([P0[0, 0], 0.0, P0[6, 6]])  # var_p m², cov_pv m²/s, var_v m²/s²
        self._P0_ang = P0[np.ix_(_IDX_ANG, _IDX_ANG)]
        self._gate = gate_threshold(self.cfg)
        self._gate3 = gate_threshold(self.cfg, dof=3)
        self._stale_mode = self.cfg.loss.mode == "last_observation"
        self._reinit_after = self.cfg.gating.reinit_after_rejections
        if self.adaptive:
            lin, ang = model_densities(self.cfg.noise, self.cfg.adaptive)
            self._mu0 = initial_probs(self.cfg.adaptive)
        else:
            lin, ang = np.array([self.cfg.noise.accel_density]), np.array([self.cfg.noise.ang_accel_density])
            self._mu0 = np.ones(1)
        #: Per-row (M·N,) linear (m²/s³) and angular (rad²/s³) acceleration densities.
        self.accel_density = np.repeat(lin, N)
        self.ang_accel_density = np.repeat(ang, N)
        self._cache_dt: float | None = None
        MN = M * N
        self._p = np.zeros((MN, 3))
        self._q = np.tile([1.0, 0.0, 0.0, 0.0], (MN, 1))
        self._v = np.zeros((MN, 3))
        self._w = np.zeros((MN, 3))
        self._C = np.tile(self._C0, (MN, 1))  # (MN, 3) translational block C ⊗ I₃
        self._Pa = np.tile(self._P0_ang, (MN, 1, 1))  # (MN, 6, 6) over [δθ, δω]
        self.mode_probs = np.tile(self._mu0, (N, 1))
        self.initialized = np.zeros(N, dtype=bool)
        self.time_since_update = np.full(N, np.inf)
        self.nis = np.full(N, np.nan)
        self.status = np.full(N, STATUS_NONE, dtype=np.int8)
        self.n_rejected = np.zeros(N, dtype=np.int64)
        self._z_last_p = np.zeros((N, 3))
        self._z_last_q = np.tile([1.0, 0.0, 0.0, 0.0], (N, 1))
        self._has_last = np.zeros(N, dtype=bool)
        self._z_rej_p = np.zeros((N, 3))  # last gated measurement of the current streak
        self._z_rej_q = np.tile([1.0, 0.0, 0.0, 0.0], (N, 1))
        self._t_rej = np.full(N, np.inf)  # s since it
        #: Per-env box (N, 3) m, world frame, the coasting mean is kept in (``[loss] bound_to_workspace``,
        #: :meth:`set_bounds`); unbounded until set.
        self.lower = np.full((N, 3), -np.inf)
        self.upper = np.full((N, 3), np.inf)
        loss = self.cfg.loss
        self._max_speed, self._excess_tau, self._bounded = loss.max_speed, loss.excess_speed_tau, loss.bound_to_workspace
        self._combined = None

    # ------------------------------------------------------------------ helpers
    def _rows(self, env_idx: NDArray[np.intp]) -> NDArray[np.intp]:
        """Row indices (all models) of envs ``env_idx``."""
        return (np.arange(self.M)[:, None] * self.n + env_idx[None, :]).reshape(-1)

    def _tile(self, a: np.ndarray) -> np.ndarray:
        return a if self.M == 1 else np.concatenate([a] * self.M, axis=0)

    def _index(self, mask_or_indices: ArrayLike | None) -> NDArray[np.intp]:
        if mask_or_indices is None:
            return np.arange(self.n)
        sel = np.asarray(mask_or_indices)
        if sel.dtype == bool:
            if sel.shape != (self.n,):
                raise EstimatorStateError(f"mask must have shape ({self.n},), got {sel.shape}")
            return np.flatnonzero(sel)
        return np.asarray(sel, dtype=np.intp).reshape(-1)

    def _models(self, a: np.ndarray) -> np.ndarray:
        """(M·N, ...) -> (M, N, ...) view."""
        return a.reshape((self.M, self.n) + a.shape[1:])

    @staticmethod
    def _lin_block(C: FloatArray) -> FloatArray:
        """``C ⊗ I₃`` (K, 6, 6) over ``[δp, δv]`` from (K, 3) ``[var_p, cov_pv, var_v]``."""
        P = np.zeros(C.shape[:-1] + (6, 6))
        for i in range(3):
            P[..., i, i] = C[..., 0]
            P[..., i, 3 + i] = P[..., 3 + i, i] = C[..., 1]
            P[..., 3 + i, 3 + i] = C[..., 2]
        return P

    @classmethod
    def _assemble(cls, C: FloatArray, Pa: FloatArray) -> FloatArray:
        """(K, 3) and (K, 6, 6) blocks -> (K, 12, 12) in the ``[δp, δθ, δv, δω]`` layout."""
        P = np.zeros(Pa.shape[:-2] + (DIM_DX, DIM_DX))
        il, ia = np.array(_IDX_LIN), np.array(_IDX_ANG)
        P[..., il[:, None], il[None, :]] = cls._lin_block(C)
        P[..., ia[:, None], ia[None, :]] = Pa
        return P

    # ------------------------------------------------------------------ set-up
    def reset(
        self,
        mask_or_indices: ArrayLike | None,
        T_world_obj: ArrayLike | None = None,
        *,
        p_world_obj: ArrayLike | None = None,
        q_world_obj: ArrayLike | None = None,
        v_world: ArrayLike | None = None,
        w_world: ArrayLike | None = None,
    ) -> None:
        """(Re)start the selected envs (bool mask (N,), indices, or None = all) at given poses.

        Poses: ``T_world_obj`` (K, 4, 4) for the K selected envs (or one (4, 4) for all of them), or
        ``p_world_obj`` (K, 3) m and ``q_world_obj`` (K, 4) wxyz.  Velocities (K, 3) default to 0.
        """
        idx = self._index(mask_or_indices)
        k = idx.size
        if k == 0:
            return
        if T_world_obj is not None:
            T = np.asarray(T_world_obj, dtype=float)
            if T.shape != (k, 4, 4):
                T = np.broadcast_to(T, (k, 4, 4))
            T = np.ascontiguousarray(T)
            p = T[:, :3, 3]
            q = mat_to_quat_batch(T)
        else:
            if p_world_obj is None or q_world_obj is None:
                raise EstimatorStateError("reset needs T_world_obj or both p_world_obj and q_world_obj")
            p = np.broadcast_to(np.asarray(p_world_obj, dtype=float), (k, 3))
            q = quat_normalize(np.broadcast_to(np.asarray(q_world_obj, dtype=float), (k, 4)))
        if not (np.isfinite(p).all() and np.isfinite(q).all()):
            raise EstimatorStateError("reset poses must be finite")
        v = np.zeros((k, 3)) if v_world is None else np.broadcast_to(np.asarray(v_world, float), (k, 3))
        w = np.zeros((k, 3)) if w_world is None else np.broadcast_to(np.asarray(w_world, float), (k, 3))
        rows = self._rows(idx)
        self._p[rows] = self._tile(p)
        self._q[rows] = self._tile(q)
        self._v[rows] = self._tile(v)
        self._w[rows] = self._tile(w)
        self._C[rows] = self._C0
        self._Pa[rows] = self._P0_ang
        self.mode_probs[idx] = self._mu0
        self.initialized[idx] = True
        self.time_since_update[idx] = 0.0
        self.n_rejected[idx] = 0
        self._t_rej[idx] = np.inf
        self.status[idx] = STATUS_REINIT
        self._z_last_p[idx] = p
        self._z_last_q[idx] = q
        self._has_last[idx] = True
        self._combined = None

    def set_bounds(self, mask_or_indices: ArrayLike | None, lower: ArrayLike, upper: ArrayLike) -> None:
        """The box (K, 3) or (3,) m, world frame, the selected envs' object moves in: while coasting the
        predicted position is kept inside it (``[loss] bound_to_workspace``; no effect when False)."""
        idx = self._index(mask_or_indices)
        lo = np.broadcast_to(np.asarray(lower, float), (idx.size, 3))
        hi = np.broadcast_to(np.asarray(upper, float), (idx.size, 3))
        if np.isnan(lo).any() or np.isnan(hi).any() or (lo > hi).any():
            raise EstimatorStateError("set_bounds needs lower <= upper (no NaN)")
        self.lower[idx], self.upper[idx] = lo, hi

    def invalidate(self, mask_or_indices: ArrayLike | None) -> None:
        """Mark envs uninitialised (e.g. a new episode with an unknown object pose)."""
        idx = self._index(mask_or_indices)
        self.initialized[idx] = False
        self.time_since_update[idx] = np.inf
        self._has_last[idx] = False
        self.status[idx] = STATUS_NONE

    # ------------------------------------------------------------------ predict
    def _model_for(self, dt: float) -> None:
        if dt != self._cache_dt:
            self._cache_dt = dt
            # per-axis constant-velocity noise for unit density, order [x(3), ẋ(3)] (filterpy)
            self._Q_unit = Q_continuous_white_noise(2, dt, 1.0, block_size=3, order_by_dim=False)
            self._q_unit_lin = self._Q_unit[[0, 0, 3], [0, 3, 3]]  # dt³/3, dt²/2, dt
            if self.adaptive:
                self._Pi = transition_matrix(dt, self.cfg.adaptive)

    def _mix(self) -> None:
        """IMM mixing step on the model rows."""
        m = self._models
        MN = self.M * self.n
        p, q, v, w, C, Pa, c = imm_mix(self.mode_probs, self._Pi, m(self._p), m(self._q), m(self._v),
                                       m(self._w), m(self._C), m(self._Pa))
        self._p, self._q = p.reshape(MN, 3), q.reshape(MN, 4)
        self._v, self._w = v.reshape(MN, 3), w.reshape(MN, 3)
        self._C, self._Pa = C.reshape(MN, 3), Pa.reshape(MN, 6, 6)
        self.mode_probs = c

    def predict(self, dt: float) -> None:
        """Propagate all envs by ``dt`` s: ``p ← p + v dt``, ``q ← exp(w dt) ⊗ q``, ``P ← F P Fᵀ + Q``.

        For the IMM the models are mixed first and the mode probabilities propagated.  Envs that fused
        no fresh pose since their last prediction get the coasting prior of ``[loss]``
        (:mod:`karl.estimation.model`): the speed above ``max_speed`` decays, and the position stays in
        the box of :meth:`set_bounds`.
        """
        if not (dt > 0.0 and np.isfinite(dt)):
            raise EstimatorStateError(f"dt must be positive and finite, got {dt!r}")
        self._model_for(dt)
        if self.adaptive:
            self._mix()
        # coasting: no fresh pose fused since the last prediction (karl.estimation.model, coasting prior)
        coast = self.initialized & (self.time_since_update > 0.0)
        if self.M > 1:
            coast = np.tile(coast, self.M)
        decay_excess_speed(self._v, coast, self._max_speed, self._excess_tau, float(dt))
        # p ← p + v dt, q ← exp(w dt) ⊗ q; translational C' = F C Fᵀ + q_a [dt³/3, dt²/2, dt] with
        # F = [[1, dt], [0, 1]] per axis; rotational Pa' = F Pa Fᵀ + q_α Q with
        # F = [[R(w dt), dt J_l(w dt)], [0, I]]  (compiled row loop, karl.estimation.kernels)
        self._p, self._q, self._C, self._Pa = predict_rows(
            self._p, self._q, self._v, self._w, self._C, self._Pa, float(dt), self._q_unit_lin,
            self.accel_density, self.ang_accel_density, self._Q_unit,
        )
        if self._bounded:
            M = self.M
            lo, hi = (self.lower, self.upper) if M == 1 else (np.tile(self.lower, (M, 1)), np.tile(self.upper, (M, 1)))
            spread = clamp_to_box(self._p, self._v, coast, lo, hi, self.cfg.loss.wall_turn_back)
            if spread is not None:
                self._C += spread
        self.time_since_update = np.where(self.initialized, self.time_since_update + dt, np.inf)
        self._t_rej += dt
        self._combined = None

    # ------------------------------------------------------------------ update
    def update(
        self, z_pos: ArrayLike | None, z_quat: ArrayLike | None, valid: ArrayLike | None = None
    ) -> NDArray[np.bool_]:
        """Fuse per-env pose measurements ``z_pos`` (N, 3) m, ``z_quat`` (N, 4) wxyz, world←obj.

        ``valid`` (N,) bool marks envs with a measurement (None = all, unless NaN).  Non-finite
        measurements are never fused.  Envs without a usable one predict only, or re-use their last
        accepted observation in ``last_observation`` mode.  Uninitialised envs with a measurement
        are initialised from it.  Returns ``accepted`` (N,) bool: a fresh measurement was fused (or
        (re)initialised the env).  ``z_pos = None`` means no measurement anywhere.
        """
        N, M = self.n, self.M
        if z_pos is None or z_quat is None:
            z_pos = np.full((N, 3), np.nan)
            z_quat = np.full((N, 4), np.nan)
            valid = np.zeros(N, dtype=bool)
        z_pos = np.asarray(z_pos, dtype=float)
        z_quat = np.asarray(z_quat, dtype=float)
        if z_pos.shape != (N, 3) or z_quat.shape != (N, 4):
            raise EstimatorStateError(
                f"z_pos must be ({N}, 3) and z_quat ({N}, 4); got {z_pos.shape}, {z_quat.shape}"
            )
        ok, zq_meas = valid_pose_measurements(z_pos, z_quat, valid)  # zq_meas: unit quaternions
        asked = np.ones(N, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
        invalid = asked & ~ok
        init_now = ok & ~self.initialized
        fresh = ok & self.initialized
        stale = ~ok & self.initialized & self._has_last & self._stale_mode
        use = fresh | stale
        all_fresh = bool(fresh.all())
        if all_fresh:
            zp, zq = z_pos, zq_meas
        else:  # the pose each row fuses: fresh, stale (last observation) or a harmless placeholder
            zp = np.where(fresh[:, None], z_pos, np.where(stale[:, None], self._z_last_p, 0.0))
            zq = np.where(fresh[:, None], zq_meas,
                          np.where(stale[:, None], self._z_last_q, np.array([1.0, 0.0, 0.0, 0.0])))
        rs = np.where(stale, self._stale_scale, 1.0)  # (N,) R multiplier
        use_r, rs_r = self._tile(use), self._tile(rs)

        # --- innovation y = [p_meas − p, log(q_meas ⊗ q⁻¹)] on every model row; translational
        # s = var_p + r per axis, rotational S = P_θθ + r I (3×3); d² = yᵀ S⁻¹ y (S is block-diagonal)
        rp = rs_r * self._r_p  # (MN,) m²
        ra = rs_r * self._r_th  # (MN,) rad²
        yp, ya, Si, s, d2p, d2r, logdet_a = innovation_rows(
            self._p, self._q, self._C, self._Pa, self._tile(zp), self._tile(zq), use_r, rp, ra
        )
        d2 = d2p + d2r
        d2f = np.where(np.isfinite(d2), d2, np.inf)
        d2_env = d2f if M == 1 else np.min(d2f.reshape(M, N), axis=0)
        passed = use & (d2_env <= self._gate)  # gated out only when every model rejects it
        passed_r = self._tile(passed) & np.isfinite(d2)
        all_passed = bool(passed_r.all())
        # --- correction (Joseph form) and error reset on the passed rows, see correct_rows
        self._p, self._q, self._v, self._w, self._C, self._Pa = correct_rows(
            self._p, self._q, self._v, self._w, self._C, self._Pa, yp, ya, Si, s, passed_r, rp, ra
        )
        if self.adaptive:
            loglik = (-0.5 * (d2 + 3.0 * np.log(s) + logdet_a + 6 * _LOG_2PI)).reshape(M, N).T  # (N, M)
            self.mode_probs = update_mode_probs(self.mode_probs, loglik, passed)

        # --- bookkeeping
        accepted = fresh & passed
        gated = fresh & ~passed
        self.nis = np.where(use, d2_env, np.nan)
        status = np.full(N, STATUS_NONE, dtype=np.int8)
        status[stale & passed] = STATUS_STALE
        status[invalid] = STATUS_INVALID
        status[gated] = STATUS_GATED
        status[accepted] = STATUS_ACCEPTED
        self.status = status
        self.time_since_update[accepted] = 0.0
        self.n_rejected[accepted] = 0
        self._combined = None
        if all_fresh and all_passed:
            self._z_last_p = zp.copy()
            self._z_last_q = zq
        else:
            self.n_rejected[gated] += 1
            self._z_last_p[accepted] = zp[accepted]
            self._z_last_q[accepted] = zq[accepted]
        reinit = gated & (self.n_rejected > self._reinit_after) if self._reinit_after else np.zeros(N, bool)
        if reinit.any():
            e = np.flatnonzero(reinit)
            self._reinit_blocks(e, zp, zq, d2p[e], d2r[e])  # model 0's block statistics decide
        streak = gated & ~reinit
        if streak.any():
            self._z_rej_p[streak] = zp[streak]
            self._z_rej_q[streak] = zq[streak]
            self._t_rej[streak] = 0.0
        if init_now.any():
            self.reset(init_now, p_world_obj=z_pos[init_now], q_world_obj=zq_meas[init_now])
        return accepted | reinit | init_now

    def _reinit_blocks(self, e: NDArray[np.intp], zp: FloatArray, zq: FloatArray, d2p: FloatArray,
                       d2r: FloatArray) -> None:
        """Block-wise re-initialisation of envs ``e`` at their measurements after persistent gate failures.

        As ``PoseEKF._reinit_blocks``: the translational block (p, v) restarts when the position
        residual alone fails its χ²(3) gate (``d2p`` (K,)), the rotational block (q, w) when the
        rotation residual does (``d2r``), both when neither fails alone.  Velocities are initiated
        from the previous rejected measurement of the streak and this one (two-point initiation).
        """
        bad_p, bad_r = ~(d2p <= self._gate3), ~(d2r <= self._gate3)
        both = ~(bad_p | bad_r)
        bad_p |= both
        bad_r |= both
        rows = self._rows(e)
        bp, br = self._tile(bad_p), self._tile(bad_r)
        self._C[rows] = np.where(bp[:, None], self._C0, self._C[rows])
        self._Pa[rows] = np.where(br[:, None, None], self._P0_ang, self._Pa[rows])
        self._p[rows] = np.where(bp[:, None], self._tile(zp[e]), self._p[rows])
        self._q[rows] = np.where(br[:, None], self._tile(zq[e]), self._q[rows])
        tr = self._t_rej[e]
        two = (tr > 0.0) & np.isfinite(tr)
        if two.any():
            tt = np.where(two, tr, 1.0)[:, None]
            v2 = (zp[e] - self._z_rej_p[e]) / tt
            w2 = quat_to_rotvec(quat_mul(zq[e], quat_conj(self._z_rej_q[e]))) / tt
            self._v[rows] = np.where(self._tile(bad_p & two)[:, None], self._tile(v2), self._v[rows])
            self._w[rows] = np.where(self._tile(bad_r & two)[:, None], self._tile(w2), self._w[rows])
        self._t_rej[e] = np.inf
        self.mode_probs[e] = self._mu0
        self.time_since_update[e] = 0.0
        self.n_rejected[e] = 0
        self.status[e] = STATUS_REINIT
        self._z_last_p[e] = zp[e]
        self._z_last_q[e] = zq[e]
        self._has_last[e] = True
        self._combined = None

    def step(self, dt: float, z_pos: ArrayLike | None, z_quat: ArrayLike | None,
             valid: ArrayLike | None = None) -> NDArray[np.bool_]:
        """``predict(dt)`` then ``update(z_pos, z_quat, valid)``."""
        self.predict(dt)
        return self.update(z_pos, z_quat, valid)

    # ------------------------------------------------------------------ belief
    def _belief(self):
        """Combined ``(p, q, v, w, C_lin, P_ang)`` per env (the model itself when M = 1)."""
        if self.M == 1:
            return self._p, self._q, self._v, self._w, self._C, self._Pa
        if self._combined is None:
            m = self._models
            self._combined = imm_combine(self.mode_probs, m(self._p), m(self._q), m(self._v), m(self._w),
                                         m(self._C), m(self._Pa))
        return self._combined

    @property
    def p(self) -> FloatArray:
        """Mean positions ``p_world_obj`` (N, 3), m (do not modify in place)."""
        return self._belief()[0]

    @property
    def q(self) -> FloatArray:
        """Mean orientations ``q_world_obj`` (N, 4), unit wxyz."""
        return self._belief()[1]

    @property
    def v(self) -> FloatArray:
        """Mean linear velocities ``v_world`` (N, 3), m/s."""
        return self._belief()[2]

    @property
    def w(self) -> FloatArray:
        """Mean angular velocities ``w_world`` (N, 3), rad/s, world frame."""
        return self._belief()[3]

    @property
    def C_lin(self) -> FloatArray:
        """Translational covariance per axis (N, 3): ``[var_p m², cov_pv m²/s, var_v m²/s²]``."""
        return self._belief()[4]

    @property
    def P_ang(self) -> FloatArray:
        """Rotational covariance block (N, 6, 6) over ``[δθ, δω]`` (rad², rad²/s, rad²/s²)."""
        return self._belief()[5]

    @property
    def P(self) -> FloatArray:
        """Error-state covariances (N, 12, 12), layout ``[δp, δθ, δv, δω]``; assembled on each access."""
        b = self._belief()
        return self._assemble(b[4], b[5])

    mean_pos = property(lambda self: self.p.copy(), doc="Copy of :attr:`p`, (N, 3) m.")
    mean_quat = property(lambda self: self.q.copy(), doc="Copy of :attr:`q`, (N, 4) wxyz.")
    mean_vel = property(lambda self: self.v.copy(), doc="Copy of :attr:`v`, (N, 3) m/s.")
    mean_angvel = property(lambda self: self.w.copy(), doc="Copy of :attr:`w`, (N, 3) rad/s.")

    @property
    def T_world_obj(self) -> FloatArray:
        """Mean poses (N, 4, 4)."""
        return make_T_batch(np.ascontiguousarray(self.p), np.ascontiguousarray(self.q))

    @property
    def mahalanobis(self) -> FloatArray:
        """``sqrt(yᵀ S⁻¹ y)`` of this step's update per env (N,); NaN where nothing was fused."""
        return np.sqrt(self.nis)

    @property
    def pos_sigma3(self) -> FloatArray:
        """3σ position radius along the worst axis, ``3 sqrt(λmax(P_pp))`` (N,), m (isotropic here)."""
        return 3.0 * np.sqrt(np.maximum(self.C_lin[:, 0], 0.0))

    @property
    def rot_sigma3(self) -> FloatArray:
        """3σ rotation bound along the worst axis, ``3 sqrt(λmax(P_θθ))`` (N,), rad."""
        return self.rot_sigma3_of(slice(None))

    def rot_sigma3_of(self, rows: np.ndarray | slice) -> FloatArray:
        """:attr:`rot_sigma3` of envs ``rows`` only (an eigenvalue problem per env: worth sparing)."""
        return 3.0 * np.sqrt(np.maximum(np.linalg.eigvalsh(self.P_ang[rows, 0:3, 0:3])[:, -1], 0.0))

    def guard_of(self, rows: np.ndarray) -> NDArray[np.bool_]:
        """:func:`~karl.estimation.gating.grasp_allowed_for` of envs ``rows`` (m,) only (the guard's test
        alone: an uninitialised belief is not masked out here, unlike :meth:`grasp_allowed`)."""
        cfg = self.cfg
        return grasp_allowed(self.time_since_update[rows], self.pos_sigma3[rows], self.rot_sigma3_of(rows),
                             cfg.grasp_guard, stale_covariance_trusted(cfg))

    @property
    def is_lost(self) -> NDArray[np.bool_]:
        """(N,) bool: uninitialised, or 3σ position radius above ``loss.lost_pos_sigma3``."""
        return ~self.initialized | (self.pos_sigma3 > self.cfg.loss.lost_pos_sigma3)

    def grasp_allowed(self) -> NDArray[np.bool_]:
        """Premature-grasp guard per env (N,) bool, see :func:`karl.estimation.gating.grasp_allowed`."""
        return grasp_allowed_for(self) & self.initialized

    def sample(self, n_samples: int, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
        """Poses drawn from each env's belief: ``p_world_obj`` (N, S, 3) m, ``q_world_obj`` (N, S, 4).

        ``δp ~ N(0, P_pp)``, ``δθ ~ N(0, P_θθ)`` (independent: the blocks do not couple); ``p = p̂ + δp``,
        ``q = exp(δθ) ⊗ q̂``.  For the IMM the Gaussian of the combined belief is sampled.
        """
        p, q, _, _, C, Pa = self._belief()
        La = np.linalg.cholesky(Pa[:, :3, :3] + 1e-18 * np.eye(3))
        ep = np.sqrt(np.maximum(C[:, 0], 0.0))[:, None, None] * rng.standard_normal((self.n, n_samples, 3))
        ea = np.einsum("nij,nmj->nmi", La, rng.standard_normal((self.n, n_samples, 3)))
        return p[:, None, :] + ep, quat_mul(rotvec_to_quat(ea), q[:, None, :])
