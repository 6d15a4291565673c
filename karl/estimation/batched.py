"""Batched error-state EKF: N independent object-pose filters as (N, ...) arrays.

Same model, gating, loss handling and adaptation as :class:`~karl.estimation.ekf.PoseEKF` (and
numerically equal to it, see ``tests/test_estimation_batched.py``), with no per-env Python objects:
every step is a fixed number of vectorised numpy operations on ``(N, 12, 12)`` covariances and a
hand-vectorised Cholesky solve on the ``(N, 6, 6)`` innovation covariances.  Invalid or missing
measurements are per env (``valid`` mask or NaN); those envs are left untouched by the update
(or re-use their last observation in ``last_observation`` mode).

Shapes: ``p_world_obj`` (N, 3) m, ``q_world_obj`` (N, 4) wxyz world←obj, ``v_world`` (N, 3) m/s,
``w_world`` (N, 3) rad/s, ``P`` (N, 12, 12) on the error state ``[δp, δθ, δv, δω]``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from karl.estimation.adaptive import fading_factor, update_nis_average
from karl.estimation.config import EKFConfig, load_ekf_config
from karl.estimation.ekf import EstimatorStateError
from karl.estimation.gating import grasp_allowed_for, valid_pose_measurements
from karl.estimation.model import (
    DIM_DX,
    STATUS_ACCEPTED,
    STATUS_GATED,
    STATUS_INVALID,
    STATUS_NONE,
    STATUS_REINIT,
    STATUS_STALE,
    gate_threshold,
    initial_covariance,
    measurement_noise_diag,
    process_noise,
    rot_and_left_jacobian,
)
from karl.geometry import make_T, mat_to_quat, quat_conj, quat_mul, quat_normalize, quat_to_rotvec, rotvec_to_quat

FloatArray = NDArray[np.float64]


def chol_solve(S: FloatArray, B: FloatArray) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Solve ``S X = B`` for symmetric positive-definite ``S`` (N, m, m), ``B`` (N, m, k).

    Vectorised over N with a Python loop over the m columns (fast for small m, unlike a LAPACK
    call per matrix).  Returns ``(X (N, m, k), ok (N,))``; ``ok`` is False where ``S`` is not
    positive definite (those rows of ``X`` are NaN).
    """
    n, m, _ = S.shape
    L = np.zeros_like(S)
    for j in range(m):
        Lj = L[:, j, :j]
        d = S[:, j, j] - np.einsum("nk,nk->n", Lj, Lj)
        ljj = np.sqrt(np.where(d > 0.0, d, np.nan))
        L[:, j, j] = ljj
        if j + 1 < m:
            L[:, j + 1 :, j] = (S[:, j + 1 :, j] - (L[:, j + 1 :, :j] @ Lj[:, :, None])[..., 0]) / ljj[:, None]
    ok = np.isfinite(np.diagonal(L, axis1=1, axis2=2)).all(-1)
    Y = np.empty_like(B)
    for i in range(m):  # forward: L Y = B
        Y[:, i] = (B[:, i] - (L[:, i : i + 1, :i] @ Y[:, :i])[:, 0]) / L[:, i, i, None]
    X = np.empty_like(B)
    for i in range(m - 1, -1, -1):  # backward: Lᵀ X = Y
        X[:, i] = (Y[:, i] - (L[:, i + 1 :, i][:, None, :] @ X[:, i + 1 :])[:, 0]) / L[:, i, i, None]
    return X, ok


def _skew(a: FloatArray) -> FloatArray:
    """``[a]×`` for (N, 3) -> (N, 3, 3)."""
    x, y, z = a[:, 0], a[:, 1], a[:, 2]
    o = np.zeros_like(x)
    return np.stack([o, -z, y, z, o, -x, -y, x, o], -1).reshape(-1, 3, 3)


class BatchedPoseEKF:
    """N error-state pose EKFs in arrays.

    :param n: number of envs.
    :param cfg: filter config (built-in ``ekf.toml`` when None).

    All envs start uninitialised; :meth:`reset` or the first valid measurement initialises one.
    Array attributes (leading dimension N): ``p`` (N, 3), ``q`` (N, 4), ``v`` (N, 3), ``w`` (N, 3),
    ``P`` (N, 12, 12), ``initialized`` (N,) bool, ``time_since_update`` (N,) s, ``nis`` (N,),
    ``status`` (N,) int8 (``STATUS_*`` of :mod:`karl.estimation.model`), ``fading`` (N,) fading factor λ of the next prediction,
    ``n_rejected`` (N,) consecutive gated measurements.
    """

    def __init__(self, n: int, cfg: EKFConfig | None = None) -> None:
        if n < 1:
            raise EstimatorStateError(f"n must be >= 1, got {n}")
        self.n = int(n)
        self.cfg = load_ekf_config() if cfg is None else cfg
        self._r = measurement_noise_diag(self.cfg.noise)
        self._r_stale = self._r * self.cfg.loss.stale_r_scale
        self._P0 = initial_covariance(self.cfg.init)
        self._gate = gate_threshold(self.cfg)
        self._gate3 = gate_threshold(self.cfg, dof=3)
        self._stale_mode = self.cfg.loss.mode == "last_observation"
        self._reinit_after = self.cfg.gating.reinit_after_rejections
        self._cache_dt: float | None = None
        N = self.n
        self.p = np.zeros((N, 3))
        self.q = np.tile([1.0, 0.0, 0.0, 0.0], (N, 1))
        self.v = np.zeros((N, 3))
        self.w = np.zeros((N, 3))
        self.P = np.tile(self._P0, (N, 1, 1))
        self.initialized = np.zeros(N, dtype=bool)
        self.time_since_update = np.full(N, np.inf)
        self.nis = np.full(N, np.nan)
        self.status = np.full(N, STATUS_NONE, dtype=np.int8)
        self.n_rejected = np.zeros(N, dtype=np.int64)
        self.nis_ema = np.ones(N)
        self.fading = np.ones(N)
        self._z_last_p = np.zeros((N, 3))
        self._z_last_q = np.tile([1.0, 0.0, 0.0, 0.0], (N, 1))
        self._has_last = np.zeros(N, dtype=bool)

    # ------------------------------------------------------------------ set-up
    def _index(self, mask_or_indices: ArrayLike | None) -> NDArray[np.intp]:
        if mask_or_indices is None:
            return np.arange(self.n)
        sel = np.asarray(mask_or_indices)
        if sel.dtype == bool:
            if sel.shape != (self.n,):
                raise EstimatorStateError(f"mask must have shape ({self.n},), got {sel.shape}")
            return np.flatnonzero(sel)
        return np.asarray(sel, dtype=np.intp).reshape(-1)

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
            T = np.broadcast_to(np.asarray(T_world_obj, dtype=float), (k, 4, 4))
            p = T[:, :3, 3]
            q = mat_to_quat(T[:, :3, :3])
        else:
            if p_world_obj is None or q_world_obj is None:
                raise EstimatorStateError("reset needs T_world_obj or both p_world_obj and q_world_obj")
            p = np.broadcast_to(np.asarray(p_world_obj, dtype=float), (k, 3))
            q = quat_normalize(np.broadcast_to(np.asarray(q_world_obj, dtype=float), (k, 4)))
        if not (np.isfinite(p).all() and np.isfinite(q).all()):
            raise EstimatorStateError("reset poses must be finite")
        self.p[idx] = p
        self.q[idx] = q
        self.v[idx] = 0.0 if v_world is None else np.broadcast_to(np.asarray(v_world, float), (k, 3))
        self.w[idx] = 0.0 if w_world is None else np.broadcast_to(np.asarray(w_world, float), (k, 3))
        self.P[idx] = self._P0
        self.initialized[idx] = True
        self.time_since_update[idx] = 0.0
        self.n_rejected[idx] = 0
        self.nis_ema[idx] = 1.0
        self.fading[idx] = 1.0
        self.status[idx] = STATUS_REINIT
        self._z_last_p[idx] = p
        self._z_last_q[idx] = q
        self._has_last[idx] = True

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
            self._Q_base = process_noise(dt, self.cfg.noise)
            F = np.eye(DIM_DX)
            F[0:3, 6:9] = dt * np.eye(3)
            self._F_base = F

    def predict(self, dt: float) -> None:
        """Propagate all envs by ``dt`` s: ``p ← p + v dt``, ``q ← exp(w dt) ⊗ q``, ``P ← λ F P Fᵀ + Q``."""
        if not (dt > 0.0 and np.isfinite(dt)):
            raise EstimatorStateError(f"dt must be positive and finite, got {dt!r}")
        self._model_for(dt)
        phi = self.w * dt  # (N, 3) rad
        q = quat_mul(rotvec_to_quat(phi), self.q)
        self.q = q / np.linalg.norm(q, axis=-1, keepdims=True)
        self.p = self.p + self.v * dt
        Rm, Jm = rot_and_left_jacobian(phi)
        F = np.broadcast_to(self._F_base, self.P.shape).copy()
        F[:, 3:6, 3:6] = Rm
        F[:, 3:6, 9:12] = Jm * dt
        P = self.fading[:, None, None] * (F @ self.P @ np.swapaxes(F, 1, 2)) + self._Q_base  # P⁻ = λ F P Fᵀ + Q
        self.P = 0.5 * (P + np.swapaxes(P, 1, 2))
        self.time_since_update = np.where(self.initialized, self.time_since_update + dt, np.inf)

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
        N = self.n
        if z_pos is None or z_quat is None:
            z_pos = np.full((N, 3), np.nan)
            z_quat = np.full((N, 4), np.nan)
            valid = np.zeros(N, dtype=bool)
        z_pos = np.asarray(z_pos, dtype=float)
        z_quat = np.asarray(z_quat, dtype=float)
        if z_pos.shape != (N, 3) or z_quat.shape != (N, 4):
            raise EstimatorStateError(f"z_pos must be ({N}, 3) and z_quat ({N}, 4); got {z_pos.shape}, {z_quat.shape}")
        ok, zq = valid_pose_measurements(z_pos, z_quat, valid)
        asked = np.ones(N, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
        invalid = asked & ~ok
        init_now = ok & ~self.initialized
        fresh = ok & self.initialized
        stale = ~ok & self.initialized & self._has_last & self._stale_mode
        use = fresh | stale
        zp = np.where(fresh[:, None], z_pos, np.where(stale[:, None], self._z_last_p, self.p))
        zq = np.where(fresh[:, None], zq, np.where(stale[:, None], self._z_last_q, self.q))

        # residual y = [p_meas − p, log(q_meas ⊗ q⁻¹)]  (N, 6)
        y = np.concatenate([zp - self.p, quat_to_rotvec(quat_mul(zq, quat_conj(self.q)))], axis=-1)
        y[~use] = 0.0
        r = np.where(stale[:, None], self._r_stale, self._r)  # (N, 6) diag of R
        P = self.P
        S = P[:, :6, :6].copy()  # S = H P Hᵀ + R
        S[:, np.arange(6), np.arange(6)] += r
        B = np.concatenate([P[:, :6, :], y[:, :, None]], axis=2)  # (N, 6, 13)
        X, chol_ok = chol_solve(S, B)  # [S⁻¹ H P | S⁻¹ y]
        d2 = np.einsum("ni,ni->n", y, X[:, :, DIM_DX])  # Mahalanobis² yᵀ S⁻¹ y
        d2 = np.where(chol_ok, d2, np.nan)
        passed = use & (d2 <= self._gate)
        Kt = np.where(passed[:, None, None], X[:, :, :DIM_DX], 0.0)  # Kᵀ (N, 6, 12)
        K = np.swapaxes(Kt, 1, 2)  # (N, 12, 6)
        dx = (K @ y[:, :, None])[..., 0]  # δx = K y  (N, 12)
        # Joseph form P⁺ = (I − K H) P (I − K H)ᵀ + K R Kᵀ with H = [I₆ 0]
        M = P - K @ P[:, :6, :]
        P = (M - M[:, :, :6] @ Kt) + (K * r[:, None, :]) @ Kt
        # re-centre; reset Jacobian G = I + ½[δθ]× on the δθ block
        G = np.eye(3) + _skew(0.5 * dx[:, 3:6])
        P[:, 3:6] = G @ P[:, 3:6]
        P[:, :, 3:6] = P[:, :, 3:6] @ np.swapaxes(G, 1, 2)
        self.P = 0.5 * (P + np.swapaxes(P, 1, 2))
        qn = quat_mul(rotvec_to_quat(dx[:, 3:6]), self.q)
        qn = qn / np.linalg.norm(qn, axis=-1, keepdims=True)
        self.q = np.where(passed[:, None], qn, self.q)
        self.p = self.p + dx[:, 0:3]
        self.v = self.v + dx[:, 6:9]
        self.w = self.w + dx[:, 9:12]

        # bookkeeping
        accepted = fresh & passed
        gated = fresh & ~passed
        self.nis = np.where(use, d2, np.nan)
        status = np.full(N, STATUS_NONE, dtype=np.int8)
        status[stale & passed] = STATUS_STALE
        status[invalid] = STATUS_INVALID
        status[gated] = STATUS_GATED
        status[accepted] = STATUS_ACCEPTED
        self.status = status
        self.time_since_update[accepted] = 0.0
        self.n_rejected[accepted] = 0
        self.n_rejected[gated] += 1
        self._z_last_p[accepted] = zp[accepted]
        self._z_last_q[accepted] = zq[accepted]
        if self.cfg.adaptive.enabled:
            self.nis_ema = update_nis_average(self.nis_ema, d2, fresh, self.cfg.adaptive)
            self.fading = fading_factor(self.nis_ema, self.cfg.adaptive)
        reinit = gated & (self.n_rejected > self._reinit_after) if self._reinit_after else np.zeros(N, bool)
        if reinit.any():
            self._reinit_blocks(np.flatnonzero(reinit), zp, zq, y, S)
        if init_now.any():
            self.reset(init_now, p_world_obj=z_pos[init_now], q_world_obj=zq[init_now])
        return accepted | reinit | init_now

    def _reinit_blocks(self, e: NDArray[np.intp], zp: FloatArray, zq: FloatArray, y: FloatArray,
                       S: FloatArray) -> None:
        """Block-wise re-initialisation of envs ``e`` at their measurements (see ``PoseEKF._reinit_blocks``)."""
        ye, Se = y[e], S[e]
        d2p = np.einsum("ni,ni->n", ye[:, :3], np.linalg.solve(Se[:, :3, :3], ye[:, :3, None])[..., 0])
        d2r = np.einsum("ni,ni->n", ye[:, 3:], np.linalg.solve(Se[:, 3:, 3:], ye[:, 3:, None])[..., 0])
        bad_p, bad_r = ~(d2p <= self._gate3), ~(d2r <= self._gate3)
        both = ~(bad_p | bad_r)
        bad_p |= both
        bad_r |= both
        mask = np.zeros((e.size, DIM_DX), dtype=bool)
        mask[:, [0, 1, 2, 6, 7, 8]] = bad_p[:, None]
        mask[:, [3, 4, 5, 9, 10, 11]] = bad_r[:, None]
        keep = ~mask
        Pe = self.P[e] * keep[:, :, None] * keep[:, None, :]
        Pe[:, np.arange(DIM_DX), np.arange(DIM_DX)] += mask * np.diag(self._P0)
        self.P[e] = Pe
        self.p[e] = np.where(bad_p[:, None], zp[e], self.p[e])
        self.q[e] = np.where(bad_r[:, None], zq[e], self.q[e])
        self.time_since_update[e] = 0.0
        self.n_rejected[e] = 0
        self.nis_ema[e] = 1.0
        self.fading[e] = 1.0
        self.status[e] = STATUS_REINIT
        self._z_last_p[e] = zp[e]
        self._z_last_q[e] = zq[e]
        self._has_last[e] = True

    def step(self, dt: float, z_pos: ArrayLike | None, z_quat: ArrayLike | None,
             valid: ArrayLike | None = None) -> NDArray[np.bool_]:
        """``predict(dt)`` then ``update(z_pos, z_quat, valid)``."""
        self.predict(dt)
        return self.update(z_pos, z_quat, valid)

    # ------------------------------------------------------------------ queries
    @property
    def mean_pos(self) -> FloatArray:
        """Mean positions ``p_world_obj`` (N, 3), m."""
        return self.p.copy()

    @property
    def mean_quat(self) -> FloatArray:
        """Mean orientations ``q_world_obj`` (N, 4), unit wxyz."""
        return self.q.copy()

    @property
    def mean_vel(self) -> FloatArray:
        """Mean linear velocities ``v_world`` (N, 3), m/s."""
        return self.v.copy()

    @property
    def mean_angvel(self) -> FloatArray:
        """Mean angular velocities ``w_world`` (N, 3), rad/s, world frame."""
        return self.w.copy()

    @property
    def T_world_obj(self) -> FloatArray:
        """Mean poses (N, 4, 4)."""
        return make_T(self.p, self.q)

    @property
    def mahalanobis(self) -> FloatArray:
        """``sqrt(yᵀ S⁻¹ y)`` of this step's update per env (N,); NaN where nothing was fused."""
        return np.sqrt(self.nis)

    @property
    def pos_sigma3(self) -> FloatArray:
        """3σ position radius along the worst axis, ``3 sqrt(λmax(P_pp))`` (N,), m."""
        return 3.0 * np.sqrt(np.maximum(np.linalg.eigvalsh(self.P[:, 0:3, 0:3])[:, -1], 0.0))

    @property
    def rot_sigma3(self) -> FloatArray:
        """3σ rotation bound along the worst axis, ``3 sqrt(λmax(P_θθ))`` (N,), rad."""
        return 3.0 * np.sqrt(np.maximum(np.linalg.eigvalsh(self.P[:, 3:6, 3:6])[:, -1], 0.0))

    @property
    def is_lost(self) -> NDArray[np.bool_]:
        """(N,) bool: uninitialised, or 3σ position radius above ``loss.lost_pos_sigma3``."""
        return ~self.initialized | (self.pos_sigma3 > self.cfg.loss.lost_pos_sigma3)

    def grasp_allowed(self) -> NDArray[np.bool_]:
        """Premature-grasp guard per env (N,) bool, see :func:`karl.estimation.gating.grasp_allowed`."""
        return grasp_allowed_for(self) & self.initialized

    def sample(self, n_samples: int, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
        """Poses drawn from each env's belief: ``p_world_obj`` (N, M, 3) m, ``q_world_obj`` (N, M, 4)."""
        L = np.linalg.cholesky(self.P[:, :6, :6] + 1e-18 * np.eye(6))
        e = np.einsum("nij,nmj->nmi", L, rng.standard_normal((self.n, n_samples, 6)))
        p = self.p[:, None, :] + e[..., 0:3]
        q = quat_mul(rotvec_to_quat(e[..., 3:6]), self.q[:, None, :])
        return p, q
