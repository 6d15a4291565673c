"""Oracle perception for large batched evaluations and training: ground truth + measured noise.

The same role as the rendered pipeline (a pose measurement and a "mask present" flag) at a tiny
fraction of the cost:

* **pose**: the true ``T_cam_obj`` corrupted in the camera frame (OpenCV axes) by
  ``δp = bias + σ_p ⊙ ε`` and ``δθ = σ_θ ⊙ ε`` (rotation vector, left-multiplied):
  ``T_cam_obj_meas = [Exp(δθ) R | t + δp]``.  ``bias``, ``σ_p``, ``σ_θ`` and the AR(1)
  coefficient ``rho`` are *measured* from the rendered stages 3–4 and stored in
  ``perception.toml [oracle]`` (``python -m karl.perception.calibration``).
  :func:`oracle_observe` draws white noise; :class:`OracleNoise` draws the temporally correlated
  AR(1) version for envs that keep state.
* **visibility**: enough object keypoints (``camera.toml min_visible_fraction``) project inside
  the image within the depth range (:func:`frustum_visibility`) and, when a MuJoCo model is at
  hand, are not hidden behind the shelf, the wall or the robot (:func:`occluded_keypoints`, rays
  cast with ``mj_multiRay``).
"""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np

from karl.geometry import quat_to_mat, rotvec_to_quat
from karl.geometry.jit import njit, quat_to_mat_into, rotvec_to_quat_into
from karl.perception.config import OracleConfig, load_perception_config
from karl.sim import keyed_random as kr
from karl.sim.config import CameraConfig, load_camera_config

#: Geom groups the occlusion rays test: 0 = table/obstacles, 1 = object collision, 3 = robot collision.
RAY_GEOMGROUP = np.array([1, 1, 0, 1, 0, 0], np.uint8)
#: A ray that reaches this close to its keypoint (m) counts as unoccluded.
RAY_SLACK = 0.005


def frustum_visibility(
    p_cam_kp: np.ndarray,
    camera_cfg: CameraConfig | None = None,
) -> np.ndarray:
    """(N, K) bool: keypoints (N, K, 3) in the OpenCV camera frame that project inside the image
    with depth in ``[near, far]``."""
    cc = camera_cfg or load_camera_config()
    K = cc.K
    z = p_cam_kp[..., 2]
    zs = np.where(z > 1e-9, z, 1e-9)
    u = K[0, 0] * p_cam_kp[..., 0] / zs + K[0, 2]
    v = K[1, 1] * p_cam_kp[..., 1] / zs + K[1, 2]
    return (
        (z >= cc.near)
        & (z <= cc.far)
        & (u >= -0.5)
        & (u <= cc.width - 0.5)
        & (v >= -0.5)
        & (v <= cc.height - 0.5)
    )


def occluded_keypoints(
    model: mujoco.MjModel,
    datas: Sequence[mujoco.MjData],
    camera: int,
    p_world_kp: np.ndarray,
    object_body: int,
) -> np.ndarray:
    """(N, K) bool: keypoints (N, K, 3, world) hidden from camera ``camera`` by a non-object geom.

    One ``mj_multiRay`` per env from the camera centre towards its K keypoints; a keypoint is
    occluded when the first hit is a geom of another body before the ray gets within
    :data:`RAY_SLACK` of the keypoint.  ``datas`` need current kinematics.
    """
    p_world_kp = np.asarray(p_world_kp, float)
    N, Kk, _ = p_world_kp.shape
    if len(datas) != N:
        raise ValueError(f"{len(datas)} MjData for {N} keypoint sets")
    out = np.zeros((N, Kk), bool)
    for i, d in enumerate(datas):
        out[i] = occluded_in_view(model, d, camera, p_world_kp[i], object_body)
    return out


def occluded_in_view(
    model: mujoco.MjModel, data: mujoco.MjData, camera: int, p_world_kp: np.ndarray, object_body: int
) -> np.ndarray:
    """(K,) bool: which keypoints (K, 3, world) of one env are hidden (see :func:`occluded_keypoints`).

    ``data`` must hold this env's kinematics with the cameras placed (``mj_camlight``).
    """
    Kk = len(p_world_kp)
    geomid = np.zeros(Kk, np.int32)
    dist = np.zeros(Kk)
    c = data.cam_xpos[camera].copy()
    vec = p_world_kp - c
    rng_ = np.linalg.norm(vec, axis=1)
    vec = vec / np.maximum(rng_, 1e-12)[:, None]
    mujoco.mj_multiRay(
        model, data, c, vec.reshape(-1), RAY_GEOMGROUP, 1, int(model.cam_bodyid[camera]), geomid, dist, None, Kk,
        float(rng_.max() + 1.0),
    )
    hit_other = (geomid >= 0) & (model.geom_bodyid[np.maximum(geomid, 0)] != object_body)
    return hit_other & (dist < rng_ - RAY_SLACK)


def perturb_cam(T_cam_obj: np.ndarray, noise: np.ndarray, bias: np.ndarray | None = None) -> np.ndarray:
    """Apply camera-frame noise (N, 6) = (δp, δθ) to poses (N, 4, 4)."""
    T = np.array(T_cam_obj, float, copy=True)
    dR = quat_to_mat(rotvec_to_quat(noise[:, 3:]))
    T[:, :3, :3] = dR @ T[:, :3, :3]
    T[:, :3, 3] += noise[:, :3] + (0.0 if bias is None else bias)
    return T


def sample_noise(rng: np.random.Generator, n: int, cfg: OracleConfig) -> np.ndarray:
    """(n, 6) white camera-frame noise ``(δp, δθ)`` with the calibrated sigmas (no bias)."""
    sig = np.concatenate([np.asarray(cfg.pos_sigma_cam), cfg.rot_sigma_rad])
    return rng.standard_normal((n, 6)) * sig


class OracleNoise:
    """AR(1) camera-frame noise for N envs: ``e_t = ρ e_{t−1} + √(1−ρ²) σ ε_t`` (stationary σ).

    Two sources for ``e_0`` and ``ε_t``:

    * a shared ``rng`` (:meth:`reset`): draws in batch order;
    * episode keys (:meth:`reset_keyed`, :mod:`karl.sim.keyed_random`): ``e_0 = σ ε`` with ``ε`` normals
      0–5 of ``(key, NOISE, 0)`` and ``ε_t`` those of ``(key, NOISE, t)``, t = 1, 2, … counting this
      env's :meth:`sample` calls since its reset — the noise of an episode depends on nothing else.

    Call :meth:`reset` / :meth:`reset_keyed` for envs that start a new episode (or reacquire after a loss).
    """

    def __init__(self, n_envs: int, rng: np.random.Generator, cfg: OracleConfig | None = None) -> None:
        self.cfg = cfg or load_perception_config().oracle
        self.rng = rng
        self.e = sample_noise(rng, n_envs, self.cfg)
        #: (6,) stationary σ of ``(δp, δθ)``: m, rad.
        self.sigma = np.concatenate([np.asarray(self.cfg.pos_sigma_cam), self.cfg.rot_sigma_rad])
        self.keyed = np.zeros(n_envs, bool)
        self.key = np.zeros(n_envs, np.uint64)
        #: Keyed envs: number of the last innovation drawn (0 right after :meth:`reset_keyed`).
        self.step_count = np.zeros(n_envs, np.int64)

    def reset(self, idx: np.ndarray | slice | None = None) -> None:
        idx = slice(None) if idx is None else idx
        n = len(self.e[idx])
        self.e[idx] = sample_noise(self.rng, n, self.cfg)
        self.keyed[idx] = False

    def reset_keyed(self, idx: np.ndarray, keys: np.ndarray) -> None:
        """Restart envs ``idx`` from their episode keys ``keys`` (k,) uint64: ``e_0 = σ ε(key, NOISE, 0)``."""
        idx = np.asarray(idx, dtype=int).reshape(-1)
        keys = np.ascontiguousarray(keys, np.uint64).reshape(-1)
        if keys.shape != idx.shape:
            raise ValueError(f"need one key per env: {idx.size} envs, {keys.size} keys")
        self.e[idx] = kr.normal(keys, 0, kr.Stream.NOISE, 6) * self.sigma
        self.keyed[idx] = True
        self.key[idx] = keys
        self.step_count[idx] = 0

    def sample(self, steps: np.ndarray | None = None) -> np.ndarray:
        """Advance the AR(1) noise one step; returns the new (N, 6) noise (a view: do not modify).

        Keyed envs draw ``ε_t`` with ``t = step_count + 1`` (or ``steps`` (N,), e.g. the env's step
        counter, when given); the others from ``rng``.
        """
        rho = self.cfg.rho
        c = np.sqrt(1 - rho * rho)
        if not self.keyed.any():
            self.e = rho * self.e + c * sample_noise(self.rng, len(self.e), self.cfg)
            return self.e
        self.step_count[self.keyed] += 1
        t = self.step_count if steps is None else np.asarray(steps, np.int64).reshape(len(self.e))
        if self.keyed.all():
            eps = kr.normal(self.key, t, kr.Stream.NOISE, 6)
        else:
            eps = np.empty_like(self.e)
            k = np.flatnonzero(self.keyed)
            eps[k] = kr.normal(self.key[k], t[k], kr.Stream.NOISE, 6)
            legacy = np.flatnonzero(~self.keyed)
            eps[legacy] = self.rng.standard_normal((legacy.size, 6))
        eps *= c * self.sigma
        eps += rho * self.e
        self.e = eps
        return self.e


def oracle_observe(
    T_world_obj: np.ndarray,
    T_world_cam: np.ndarray,
    rng: np.random.Generator,
    *,
    keypoints_obj: np.ndarray | None = None,
    occluded: np.ndarray | None = None,
    noise: np.ndarray | None = None,
    cfg: OracleConfig | None = None,
    camera_cfg: CameraConfig | None = None,
    keypoint_count: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Batched oracle measurement.

    Args:
        T_world_obj: (N, 4, 4) true object poses.
        T_world_cam: (N, 4, 4) camera poses, OpenCV convention.
        rng: noise source (ignored when ``noise`` is given).
        keypoints_obj: (K, 3) object keypoints for visibility (object origin only if None), object
            frame, m; or (N, K, 3), each env's own (a batch over several objects).
        keypoint_count: with (N, K, 3) keypoints, (N,) how many of env ``n``'s K rows are its
            keypoints (the rest is padding); all K if None.
        occluded: (N, K) bool from :func:`occluded_keypoints` (no occlusion test if None).
        noise: (N, 6) pre-drawn camera-frame noise (e.g. :meth:`OracleNoise.sample`); white if None.
        cfg, camera_cfg: oracle calibration and camera (built-in configs by default).
    Returns:
        ``T_world_obj_meas`` (N, 4, 4) — noisy for every env, meaningful where visible — and
        ``visible`` (N,) bool.
    """
    T_world_obj = np.asarray(T_world_obj, float)
    T_world_cam = np.asarray(T_world_cam, float)
    if T_world_obj.ndim != 3 or T_world_obj.shape[1:] != (4, 4) or T_world_cam.shape != T_world_obj.shape:
        raise ValueError(f"need (N, 4, 4) poses, got {T_world_obj.shape} and {T_world_cam.shape}")
    cfg = cfg or load_perception_config().oracle
    cc = camera_cfg or load_camera_config()
    N = len(T_world_obj)
    kp, nk = _keypoint_table(keypoints_obj, keypoint_count, N)
    if occluded is None:
        occ = np.zeros((N, kp.shape[1]), bool)
    else:
        occ = np.asarray(occluded, bool)
        if occ.shape != (N, kp.shape[1]):
            raise ValueError(f"occluded must be {(N, kp.shape[1])}, got {occ.shape}")
    if noise is None:
        noise = sample_noise(rng, N, cfg)
    K = cc.K
    return _observe_kernel(
        T_world_obj, T_world_cam, kp, nk, occ, np.asarray(noise, float), np.asarray(cfg.pos_bias_cam, float),
        K[0, 0], K[1, 1], K[0, 2], K[1, 2], cc.near, cc.far, cc.width, cc.height, cc.min_visible_fraction,
    )


def _keypoint_table(keypoints_obj: np.ndarray | None, count: np.ndarray | None,
                    n: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-env keypoints (n, K, 3) (object frame, m; one set broadcast to every env) and counts (n,) int64."""
    kp = np.zeros((1, 3)) if keypoints_obj is None else np.asarray(keypoints_obj, float)
    if kp.ndim == 2:
        return np.broadcast_to(kp, (n, *kp.shape)), np.full(n, len(kp), np.int64)
    if kp.ndim != 3 or kp.shape[0] != n or kp.shape[2] != 3:
        raise ValueError(f"keypoints_obj must be (K, 3) or ({n}, K, 3), got {kp.shape}")
    nk = np.full(n, kp.shape[1], np.int64) if count is None else np.asarray(count, np.int64).reshape(n)
    return kp, nk


@njit
def _observe_kernel(T_world_obj, T_world_cam, kp, n_kp, occ, noise, bias, fx, fy, cx, cy, near, far, width,
                    height, min_fraction):
    """Per env: ``T_cam_obj = T_world_cam⁻¹ T_world_obj``; visibility of its keypoints ``kp[e, :n_kp[e]]`` as
    :func:`frustum_visibility` minus ``occ``; ``T_world_obj_meas = T_world_cam [Exp(δθ) R | t + δp + bias]``
    (the model of :func:`perturb_cam`)."""
    N = T_world_obj.shape[0]
    T_meas = np.zeros((N, 4, 4))
    visible = np.zeros(N, np.bool_)
    Tco = np.empty((3, 4))
    Tm = np.empty((3, 4))
    dq = np.empty(4)
    dR = np.empty((3, 3))
    for e in range(N):
        Tc, To = T_world_cam[e], T_world_obj[e]
        for i in range(3):  # [Rcᵀ | −Rcᵀ tc] · To
            for j in range(4):
                t = 0.0
                for k in range(3):
                    t += Tc[k, i] * (To[k, j] - (Tc[k, 3] if j == 3 else 0.0))
                Tco[i, j] = t
        seen = 0
        nk = n_kp[e]
        for m in range(nk):
            x = Tco[0, 0] * kp[e, m, 0] + Tco[0, 1] * kp[e, m, 1] + Tco[0, 2] * kp[e, m, 2] + Tco[0, 3]
            y = Tco[1, 0] * kp[e, m, 0] + Tco[1, 1] * kp[e, m, 1] + Tco[1, 2] * kp[e, m, 2] + Tco[1, 3]
            z = Tco[2, 0] * kp[e, m, 0] + Tco[2, 1] * kp[e, m, 1] + Tco[2, 2] * kp[e, m, 2] + Tco[2, 3]
            zs = z if z > 1e-9 else 1e-9
            u = fx * x / zs + cx
            v = fy * y / zs + cy
            if (near <= z <= far and -0.5 <= u <= width - 0.5 and -0.5 <= v <= height - 0.5
                    and not occ[e, m]):
                seen += 1
        visible[e] = seen / nk >= min_fraction
        rotvec_to_quat_into(noise[e, 3], noise[e, 4], noise[e, 5], dq)
        quat_to_mat_into(dq, dR)
        for i in range(3):
            for j in range(3):
                Tm[i, j] = dR[i, 0] * Tco[0, j] + dR[i, 1] * Tco[1, j] + dR[i, 2] * Tco[2, j]
            Tm[i, 3] = Tco[i, 3] + noise[e, i] + bias[i]
        for i in range(3):
            for j in range(4):
                t = Tc[i, 3] if j == 3 else 0.0
                for k in range(3):
                    t += Tc[i, k] * Tm[k, j]
                T_meas[e, i, j] = t
        T_meas[e, 3, 3] = 1.0
    return T_meas, visible


class OraclePerception:
    """Single-env oracle with the rendered pipeline's inputs: a scene's model and data.

    ``observe(data)`` returns ``(T_world_obj_meas (4, 4), visible)`` using the scene's camera,
    object keypoints and occlusion rays, with AR(1) noise that restarts after each loss.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        info,
        rng: np.random.Generator,
        cfg: OracleConfig | None = None,
        camera_cfg: CameraConfig | None = None,
    ) -> None:
        from karl.perception.camera import camera_pose_cv

        self._pose = camera_pose_cv
        self.model = model
        self.info = info
        self.cfg = cfg or load_perception_config().oracle
        self.camera_cfg = camera_cfg or load_camera_config()
        self.noise = OracleNoise(1, rng, self.cfg)
        self.keypoints = np.asarray(info.object.keypoints_obj, float)
        self._was_visible = False

    def observe(self, data: mujoco.MjData) -> tuple[np.ndarray, bool]:
        info = self.info
        T_world_obj = np.eye(4)
        T_world_obj[:3, :3] = data.xmat[info.object_body].reshape(3, 3)
        T_world_obj[:3, 3] = data.xpos[info.object_body]
        T_world_cam = self._pose(data, info.camera)
        p_world = self.keypoints @ T_world_obj[:3, :3].T + T_world_obj[:3, 3]
        occ = occluded_keypoints(self.model, [data], info.camera, p_world[None], info.object_body)
        if not self._was_visible:
            self.noise.reset()
        T_meas, vis = oracle_observe(
            T_world_obj[None],
            T_world_cam[None],
            self.noise.rng,
            keypoints_obj=self.keypoints,
            occluded=occ,
            noise=self.noise.sample(),
            cfg=self.cfg,
            camera_cfg=self.camera_cfg,
        )
        self._was_visible = bool(vis[0])
        return T_meas[0], bool(vis[0])
