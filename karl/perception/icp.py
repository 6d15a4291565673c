"""Batched point-to-plane ICP against a model cloud, and depth/mask consistency scoring.

Both work on H pose hypotheses at once (numpy, one KD-tree query per iteration for all of them).

ICP aligns the observed points ``p_cam`` (M, 3) with the model: the unknown is ``T_obj_cam``
(H, 4, 4), so the model's KD-tree (object frame) is built once per object.  Each iteration:

1. ``x = T_obj_cam · p`` (H, M, 3); nearest model point ``q`` with outward normal ``n``;
2. keep correspondences closer than the (shrinking) rejection distance whose model normal faces
   the camera (``n · (c − q) > 0``, ``c`` = camera centre in the object frame): the back of the
   object cannot be seen;
3. minimise ``Σ ρ(nᵀ(x + ω×x + t − q))² + λ Σ |x + ω×x + t − q|²`` (Huber ρ; the
   point-to-point term λ = ``icp.point_to_point_weight`` keeps planar views well posed and speeds
   up sliding motions) by one 6×6 Gauss–Newton step per
   hypothesis, ``T_obj_cam ← Exp(ω, t) · T_obj_cam``.

The score of a hypothesis multiplies

* **fitness**: the fraction of observed points within ``inlier_dist`` of the model, and
* **consistency**: model points facing the camera, projected with ``T_cam_obj`` into the image,
  must either land on the mask at the observed depth (agree) or lie behind something observed
  (occluded, neutral); a model point in front of the observed depth (seeing through the object's
  supposed surface) or agreeing in depth but off the mask is a violation.
  ``consistency = agree / (agree + violations)``, each point weighted by the cosine between its
  normal and the view ray (its projected area, i.e. the pixels it would cover).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from karl.perception.config import IcpConfig, ScoreConfig
from karl.perception.model_points import ModelCloud

#: Levenberg damping added to the 6×6 normal equations (relative to their trace).
DAMPING = 1e-6
#: Model points that project inside the image needed for a meaningful consistency score.
MIN_SCORED_POINTS = 10
#: Model points seen more obliquely than this (cos of the angle between normal and view ray) are
#: not scored: a grazing face covers almost no pixels.
GRAZING_COS = 0.2


def _skew(v: np.ndarray) -> np.ndarray:
    z = np.zeros(v.shape[:-1])
    return np.stack(
        [
            np.stack([z, -v[..., 2], v[..., 1]], -1),
            np.stack([v[..., 2], z, -v[..., 0]], -1),
            np.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """(…, 6) twist ``(ω, t)`` (rad, m) → (…, 4, 4) transform ``[Exp(ω) | t]`` (small-step form)."""
    w, t = xi[..., :3], xi[..., 3:]
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    K = _skew(w)
    ths = np.where(th < 1e-12, 1.0, th)
    a = np.where(th < 1e-12, 1.0, np.sin(ths) / ths)
    b = np.where(th < 1e-12, 0.5, (1 - np.cos(ths)) / ths**2)
    R = np.eye(3) + a * K + b * (K @ K)
    T = np.zeros(xi.shape[:-1] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def orthonormalize(T: np.ndarray) -> np.ndarray:
    """Project the rotation blocks of poses (..., 4, 4) back onto SO(3) (SVD), in place; returns T.

    Composing many incremental updates (and extrapolating them) lets round-off grow; without this
    the tracker's constant-velocity prediction doubles the drift every frame."""
    U, _, Vt = np.linalg.svd(T[..., :3, :3])
    d = np.sign(np.linalg.det(U @ Vt))
    U[..., :, 2] *= d[..., None]
    T[..., :3, :3] = U @ Vt
    return T


def _apply(T: np.ndarray, P: np.ndarray) -> np.ndarray:
    """(H, 4, 4) × (M, 3) → (H, M, 3), or (H, 4, 4) × (H, M, 3)."""
    return np.matmul(P, T[:, :3, :3].transpose(0, 2, 1)) + T[:, None, :3, 3]


@dataclass
class IcpOutput:
    """Result of :func:`icp` for H hypotheses."""

    T_obj_cam: np.ndarray  # (H, 4, 4)
    fitness: np.ndarray  # (H,) inlier fraction of the observed points
    rmse: np.ndarray  # (H,) RMS point-to-plane residual of the inliers, m
    n_corr: np.ndarray  # (H,) correspondences used in the last iteration


def correspondences(
    x: np.ndarray, cam_obj: np.ndarray, cloud: ModelCloud, max_dist: float = np.inf
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Nearest model points for (H, M, 3) points; returns (dist, q, n, facing) each (H, M[, 3]).

    Points farther than ``max_dist`` from the model get ``dist = inf`` (the KD-tree search stops
    early for them, which makes bad hypotheses cheap)."""
    H, M, _ = x.shape
    d, idx = cloud.tree.query(x.reshape(-1, 3), distance_upper_bound=max_dist)
    d = d.reshape(H, M)
    idx = np.minimum(idx.reshape(H, M), len(cloud.points) - 1)
    q = cloud.points[idx]
    n = cloud.normals[idx]
    facing = (n * (cam_obj[:, None, :] - q)).sum(-1) > 0
    return d, q, n, facing


def icp(
    p_cam: np.ndarray,
    T_obj_cam: np.ndarray,
    cloud: ModelCloud,
    cfg: IcpConfig,
    iterations: int,
) -> IcpOutput:
    """Refine H hypotheses ``T_obj_cam`` (H, 4, 4) so that ``T_obj_cam · p_cam`` lies on the model."""
    T = np.array(T_obj_cam, dtype=float, copy=True)
    H = T.shape[0]
    M = p_cam.shape[0]
    if iterations > 1:
        sched = cfg.corr_dist_start * (cfg.corr_dist_end / cfg.corr_dist_start) ** (
            np.arange(iterations) / (iterations - 1)
        )
    else:
        sched = np.array([cfg.corr_dist_end])
    active = np.ones(H, bool)
    n_corr = np.zeros(H, int)
    eye6 = np.eye(6)
    for it in range(iterations):
        idx_h = np.nonzero(active)[0]
        if len(idx_h) == 0:
            break
        Ta = T[idx_h]
        x = _apply(Ta, p_cam)  # (h, M, 3)
        d, q, n, facing = correspondences(x, Ta[:, :3, 3], cloud, sched[it])
        valid = d < sched[it]  # back faces included: overhanging points must pull at the edges
        nv = valid.sum(1)
        n_corr[idx_h] = nv
        e = x - q
        r = (e * n).sum(-1)  # point-to-plane residual (h, M)
        a = np.abs(r)
        w = np.where(a <= cfg.huber, 1.0, cfg.huber / np.maximum(a, 1e-12)) * valid
        J = np.concatenate([np.cross(x, n), n], axis=-1)  # (h, M, 6)
        Jw = J * w[..., None]
        A = np.matmul(Jw.transpose(0, 2, 1), J)  # Σ w J Jᵀ  (h, 6, 6)
        b = np.matmul(Jw.transpose(0, 2, 1), r[..., None])[..., 0]  # Σ w J r
        # point-to-point term, J_pt = [−[x]×, I]:  Σλ[x]×ᵀ[x]× = Σλ(|x|²I − xxᵀ), Σλ[x]×, ΣλI
        lam = cfg.point_to_point_weight * valid
        xl = x * lam[..., None]
        sl = lam.sum(1)
        A[:, :3, :3] += (xl * x).sum((1, 2))[:, None, None] * np.eye(3) - np.matmul(xl.transpose(0, 2, 1), x)
        Ssum = _skew(xl.sum(1))
        A[:, :3, 3:] += Ssum  # −[x]×ᵀ = [x]×
        A[:, 3:, :3] += np.swapaxes(Ssum, 1, 2)
        A[:, 3:, 3:] += sl[:, None, None] * np.eye(3)
        b[:, :3] += np.cross(x, e * lam[..., None]).sum(1)
        b[:, 3:] += (e * lam[..., None]).sum(1)
        tr = np.trace(A, axis1=1, axis2=2)[:, None, None]
        ok = nv >= cfg.min_correspondences
        A = A + (DAMPING * tr + 1e-12) * eye6
        xi = -np.linalg.solve(A, b[..., None])[..., 0]
        xi[~ok] = 0.0
        T[idx_h] = se3_exp(xi) @ Ta
        step = np.maximum(np.linalg.norm(xi[:, :3], axis=1), np.linalg.norm(xi[:, 3:], axis=1))
        done = (step < cfg.converge_step) | ~ok
        # keep iterating while the rejection distance still shrinks; stop converged ones late
        if it >= iterations // 2:
            active[idx_h[done]] = False
    orthonormalize(T)
    # final statistics
    x = _apply(T, p_cam)
    d, q, n, facing = correspondences(x, T[:, :3, 3], cloud, cfg.inlier_dist)
    inl = (d < cfg.inlier_dist) & facing
    r = ((x - q) * n).sum(-1)
    cnt = inl.sum(1)
    rmse = np.sqrt(np.where(cnt > 0, (r**2 * inl).sum(1) / np.maximum(cnt, 1), np.nan))
    return IcpOutput(T_obj_cam=T, fitness=cnt / max(M, 1), rmse=rmse, n_corr=n_corr)


def min_filter_depth(depth: np.ndarray) -> np.ndarray:
    """3×3 minimum of the depth with missing pixels (0, NaN) as 0."""
    import cv2

    d = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
    return cv2.erode(d, np.ones((3, 3), np.uint8))


def dilate(mask: np.ndarray, px: int) -> np.ndarray:
    """Square dilation of a bool mask by ``px`` pixels."""
    if px <= 0:
        return mask
    import cv2

    k = np.ones((2 * px + 1, 2 * px + 1), np.uint8)
    return cv2.dilate(mask.astype(np.uint8), k).astype(bool)


def consistency(
    T_cam_obj: np.ndarray,
    cloud_pts: np.ndarray,
    cloud_nrm: np.ndarray,
    depth: np.ndarray,
    mask_dilated: np.ndarray,
    K: np.ndarray,
    cfg: ScoreConfig,
    depth_min: np.ndarray | None = None,
) -> np.ndarray:
    """Depth/mask consistency in [0, 1] of H hypotheses ``T_cam_obj`` (H, 4, 4) (see module doc)."""
    Hh, Wimg = depth.shape
    y = _apply(T_cam_obj, cloud_pts)  # (H, S, 3)
    nc = np.einsum("hij,sj->hsi", T_cam_obj[:, :3, :3], cloud_nrm)
    # projected-area weight: cos of the angle between the outward normal and the ray to the camera
    cos = -np.einsum("hsi,hsi->hs", nc, y) / np.maximum(np.linalg.norm(y, axis=-1), 1e-9)
    w = np.where(cos > GRAZING_COS, cos, 0.0)
    z = y[..., 2]
    zs = np.where(z > 1e-6, z, 1e-6)
    u = np.rint(K[0, 0] * y[..., 0] / zs + K[0, 2]).astype(np.int64)
    v = np.rint(K[1, 1] * y[..., 1] / zs + K[1, 2]).astype(np.int64)
    inside = (w > 0) & (z > 1e-6) & (u >= 0) & (u < Wimg) & (v >= 0) & (v < Hh)
    uc = np.clip(u, 0, Wimg - 1)
    vc = np.clip(v, 0, Hh - 1)
    d_obs = depth[vc, uc]
    m_obs = mask_dilated[vc, uc]
    has = inside & np.isfinite(d_obs) & (d_obs > 0)
    near = np.abs(z - d_obs) < cfg.depth_tolerance
    agree = has & near & m_obs
    # seeing through the model: judged on the 3×3 minimum of the depth (missing = 0), so silhouette
    # pixels, thin parts one pixel off and dropped edge pixels do not count as violations
    d_min = d_obs if depth_min is None else depth_min[vc, uc]
    see_through = has & (d_min > z + cfg.free_space_tolerance)
    off_mask = has & near & ~m_obs
    bad = see_through | off_mask
    na = (w * agree).sum(1)
    nb = (w * bad).sum(1)
    tot = na + nb
    n_scored = (agree | bad).sum(1)
    return np.where(n_scored >= MIN_SCORED_POINTS, na / np.maximum(tot, 1e-12), 0.0)
