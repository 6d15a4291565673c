"""6-D pose registration from masked depth and the object model (FoundationPose's role).

:class:`IcpRegistrar` generates rotation hypotheses, places each so that the centroid of the
model surface it would show the camera coincides with the centroid of the observed points,
refines all of them with batched point-to-plane ICP (:mod:`karl.perception.icp`), scores them by
ICP fitness × depth/mask consistency, refines the best few further, and returns ``T_cam_obj``.

* **cold start** (no prior): ``registration.cold_hypotheses`` rotations spread uniformly over
  SO(3) (a fixed, seeded set), plus ``cold_upright_yaws`` upright poses (object z = world up, from
  the frame's camera pose) because objects usually stand on the table, and after the coarse
  stage a sweep of the best pose about the object's z axis (near-symmetric objects);
* **seeded start** (prior = the EKF mean in camera coordinates, after a tracking loss): at most
  ``registration.seeded_hypotheses`` ≤ 60 hypotheses (KARL §IV-B), the prior itself plus
  rotations within ``seeded_rot_spread_deg`` of it.

Bad input (empty / all-NaN depth, a mask of a few pixels, no mask) returns a
:class:`~karl.perception.protocols.PoseResult` with ``T_cam_obj=None`` and a ``reason``.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from karl.geometry import invert, quat_to_mat, random_quat, rotvec_to_quat
from karl.objects.spec import ObjectSpec
from karl.perception.camera import RgbdFrame, backproject, valid_depth
from karl.perception.config import PerceptionConfig, load_perception_config
from karl.perception.icp import consistency, dilate, icp, min_filter_depth
from karl.perception.model_points import ModelCloud, model_cloud
from karl.perception.protocols import PoseResult, Reason

#: Model points used to score hypotheses (subsampled from the model cloud).
SCORE_POINTS = 400


def fibonacci_sphere(n: int) -> np.ndarray:
    """(n, 3) nearly uniform unit vectors."""
    k = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * k / n)
    theta = np.pi * (1 + 5**0.5) * k
    return np.column_stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)])


def cold_rotations(n: int, seed: int = 0) -> np.ndarray:
    """(n, 3, 3) rotations spread over SO(3): a seeded uniform sample, identity first."""
    q = random_quat(np.random.default_rng(seed), n)
    q[0] = [1.0, 0.0, 0.0, 0.0]
    return quat_to_mat(q)


def upright_rotations(T_world_cam: np.ndarray, n_yaw: int) -> np.ndarray:
    """(n_yaw, 3, 3) camera-frame rotations of an upright object (object z = world +z) at equally
    spaced yaws."""
    yaw = 2 * np.pi * np.arange(n_yaw) / n_yaw
    R_world_obj = quat_to_mat(rotvec_to_quat(np.column_stack([np.zeros(n_yaw), np.zeros(n_yaw), yaw])))
    return np.asarray(T_world_cam)[:3, :3].T @ R_world_obj


def seeded_rotations(R_prior: np.ndarray, n: int, spread_rad: float) -> np.ndarray:
    """(n, 3, 3): the prior and rotations of up to ``spread_rad`` about axes spread on the sphere
    (applied in the camera frame), two angle shells."""
    if n <= 1:
        return R_prior[None]
    m = n - 1
    n_in = m // 2
    axes = np.concatenate([fibonacci_sphere(n_in), fibonacci_sphere(m - n_in)])
    ang = np.concatenate([np.full(n_in, 0.5 * spread_rad), np.full(m - n_in, spread_rad)])
    dR = quat_to_mat(rotvec_to_quat(axes * ang[:, None]))
    return np.concatenate([R_prior[None], dR @ R_prior])


def distinct_best(T: np.ndarray, score: np.ndarray, k: int, min_angle: float, min_dist: float) -> np.ndarray:
    """Indices of up to ``k`` best-scoring poses (H, 4, 4), each differing from those already
    picked by more than ``min_angle`` (rad) or ``min_dist`` (m): a non-maximum suppression."""
    order = np.argsort(-score)
    picked: list[int] = []
    for i in order:
        if len(picked) == k:
            break
        if picked:
            Rp = T[picked, :3, :3]
            c = (np.trace(Rp.transpose(0, 2, 1) @ T[i, :3, :3], axis1=1, axis2=2) - 1) / 2
            ang = np.arccos(np.clip(c, -1, 1))
            dist = np.linalg.norm(T[picked, :3, 3] - T[i, :3, 3], axis=1)
            if np.any((ang < min_angle) & (dist < min_dist)):
                continue
        picked.append(int(i))
    return np.asarray(picked, int)


class IcpRegistrar:
    """Hypotheses + ICP + depth/mask scoring: implements :class:`~karl.perception.protocols.PoseRegistrar`.

    Args:
        obj: the object (its parts give the model cloud).
        cfg: perception config (the built-in one by default).
    """

    def __init__(self, obj: ObjectSpec, cfg: PerceptionConfig | None = None) -> None:
        self.cfg = cfg or load_perception_config()
        self.obj = obj
        self.cloud: ModelCloud = model_cloud(obj, self.cfg.model.n_points, self.cfg.model.seed)
        sel = np.linspace(0, len(self.cloud.points) - 1, min(SCORE_POINTS, len(self.cloud.points))).astype(
            int
        )
        self._score_pts = self.cloud.points[sel]
        self._score_nrm = self.cloud.normals[sel]
        self._cold_R = cold_rotations(self.cfg.registration.cold_hypotheses, self.cfg.model.seed)

    # ------------------------------------------------------------------ observations
    def observed_points(
        self, frame: RgbdFrame, mask: np.ndarray | None
    ) -> tuple[np.ndarray | None, str | None]:
        """Masked camera-frame points with gross outliers removed, or (None, reason)."""
        depth = frame.depth
        if depth.size == 0 or not valid_depth(depth).any():
            return None, Reason.NO_DEPTH
        if mask is None or not np.any(mask):
            return None, Reason.NOT_IN_VIEW
        if mask.shape != depth.shape:
            raise ValueError(f"mask {mask.shape} and depth {depth.shape} differ in shape")
        P = backproject(depth, frame.K, mask)
        if len(P) == 0:
            return None, Reason.DEPTH_OUT_OF_RANGE
        # mask bleeding / flying pixels: keep points within one diameter of the median depth
        zmed = np.median(P[:, 2])
        P = P[np.abs(P[:, 2] - zmed) < self.cloud.diameter]
        if len(P) < self.cfg.registration.min_points:
            return None, Reason.TOO_FEW_POINTS
        return P, None

    @staticmethod
    def _subsample(P: np.ndarray, n: int) -> np.ndarray:
        if len(P) <= n:
            return P
        return P[np.linspace(0, len(P) - 1, n).astype(int)]

    def centroid_translations(self, R_cam_obj: np.ndarray, P: np.ndarray) -> np.ndarray:
        """(H, 3) translations putting the centroid of the model surface that faces the camera
        (weighted by its pixel density cos θ / z²), for each rotation (H, 3, 3), on the centroid of
        the observed points."""
        c_obs = P.mean(0)
        view = c_obs / np.linalg.norm(c_obs)
        nc = np.einsum("hij,sj->hsi", R_cam_obj, self._score_nrm)
        pc = np.einsum("hij,sj->hsi", R_cam_obj, self._score_pts)  # rotated model points (H, S, 3)
        # pixels sample a surface with density ∝ cos(normal, view ray) / z²: weight the model alike
        cos = np.maximum(-(nc @ view), 0.0)  # (H, S)
        t = c_obs[None] - (cos[..., None] * pc).sum(1) / np.maximum(cos.sum(1), 1e-12)[:, None]
        for _ in range(2):  # the 1/z² factor needs the depth, i.e. the translation: fixed point
            z = np.maximum(pc[..., 2] + t[:, None, 2], 1e-3)
            w = cos / (z * z)
            t = c_obs[None] - (w[..., None] * pc).sum(1) / np.maximum(w.sum(1), 1e-12)[:, None]
        return t

    # ------------------------------------------------------------------ scoring
    def score(
        self,
        T_cam_obj: np.ndarray,
        fitness: np.ndarray,
        frame: RgbdFrame,
        mask_dilated: np.ndarray,
        depth_min: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Combined score and consistency of H hypotheses (``depth_min``: :func:`min_filter_depth`
        of the frame, computed here when not given)."""
        sc = self.cfg.score
        if depth_min is None:
            depth_min = min_filter_depth(frame.depth)
        cons = consistency(
            T_cam_obj, self._score_pts, self._score_nrm, frame.depth, mask_dilated, frame.K, sc, depth_min
        )
        total = np.power(np.clip(fitness, 0, 1), sc.weight_fitness) * np.power(cons, sc.weight_consistency)
        return total, cons

    # ------------------------------------------------------------------ main entry
    def register(
        self, frame: RgbdFrame, mask: np.ndarray | None, prior_T_cam_obj: np.ndarray | None = None
    ) -> PoseResult:
        """Estimate ``T_cam_obj`` from the masked depth; seeded when ``prior_T_cam_obj`` is given."""
        t0 = time.perf_counter()
        rc = self.cfg.registration
        P, reason = self.observed_points(frame, mask)
        if P is None:
            return PoseResult(
                None,
                reason=reason,
                ms=(time.perf_counter() - t0) * 1e3,
                extras={"seeded": prior_T_cam_obj is not None},
            )
        seeded = prior_T_cam_obj is not None
        if seeded:
            prior = np.asarray(prior_T_cam_obj, float)
            if prior.shape != (4, 4) or not np.all(np.isfinite(prior)):
                raise ValueError("prior_T_cam_obj must be a finite (4, 4) pose")
            R = seeded_rotations(prior[:3, :3], rc.seeded_hypotheses, np.deg2rad(rc.seeded_rot_spread_deg))
            t = self.centroid_translations(R, P)
            t[0] = prior[:3, 3]  # the prior exactly as given
        else:
            R = self._cold_R
            if frame.T_world_cam is not None and rc.cold_upright_yaws > 0:
                # objects usually stand on the table: add upright poses (object z = world up)
                R = np.concatenate([upright_rotations(frame.T_world_cam, rc.cold_upright_yaws), R])
            t = self.centroid_translations(R, P)
        T_cam_obj = np.zeros((len(R), 4, 4))
        T_cam_obj[:, :3, :3] = R
        T_cam_obj[:, :3, 3] = t
        T_cam_obj[:, 3, 3] = 1.0
        mask_d = dilate(mask, self.cfg.score.mask_dilate_px)
        dmin = min_filter_depth(frame.depth)
        # coarse: all hypotheses, few points
        Pc = self._subsample(P, rc.coarse_points)
        coarse_icp = dataclasses.replace(
            self.cfg.icp, corr_dist_start=max(rc.coarse_corr_dist, self.cfg.icp.corr_dist_start)
        )
        out = icp(Pc, invert(T_cam_obj), self.cloud, coarse_icp, rc.coarse_iterations)
        T_c = invert(out.T_obj_cam)
        s, _ = self.score(T_c, out.fitness, frame, mask_d, dmin)
        top = distinct_best(T_c, s, rc.refine_top_k, np.deg2rad(rc.distinct_deg), rc.distinct_m)
        T_start = out.T_obj_cam[top]
        if not seeded and rc.cold_axis_sweep > 1:
            # near-symmetric objects (a cup whose handle is barely seen) converge to the body at the
            # wrong angle: also try the best coarse pose turned about the object's z axis
            ang = 2 * np.pi * np.arange(1, rc.cold_axis_sweep) / rc.cold_axis_sweep
            Rz = quat_to_mat(rotvec_to_quat(np.column_stack([np.zeros_like(ang), np.zeros_like(ang), ang])))
            T_sw = np.repeat(T_c[top[:1]], len(ang), axis=0)
            T_sw[:, :3, :3] = T_sw[:, :3, :3] @ Rz
            T_sw[:, :3, 3] = self.centroid_translations(T_sw[:, :3, :3], P)
            T_start = np.concatenate([T_start, invert(T_sw)])
        # refine: best few, more points and iterations
        Pr = self._subsample(P, rc.refine_points)
        out2 = icp(Pr, T_start, self.cloud, self.cfg.icp, rc.refine_iterations)
        T_r = invert(out2.T_obj_cam)
        s2, cons2 = self.score(T_r, out2.fitness, frame, mask_d, dmin)
        b = int(np.argmax(s2))
        ms = (time.perf_counter() - t0) * 1e3
        extras = {
            "seeded": seeded,
            "consistency": float(cons2[b]),
            "icp_fitness": float(out2.fitness[b]),
            "coarse_best": float(s.max()),
        }
        res = PoseResult(
            T_r[b],
            fitness=float(s2[b]),
            rmse=float(out2.rmse[b]),
            n_points=len(P),
            n_hypotheses=len(R) + len(T_start) - len(top),
            ms=ms,
            extras=extras,
        )
        if s2[b] < rc.min_score:
            res.reason = Reason.LOW_SCORE
            res.extras["rejected_T_cam_obj"] = T_r[b].tolist()
            res.T_cam_obj = None
        return res
