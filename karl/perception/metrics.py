"""Pose-error metrics: translation error, symmetry-aware rotation error, ADD and ADD-S.

Symmetry: ``ObjectSpec.symmetric`` declares continuous symmetry (``"z"``: any rotation about
the object's z axis; ``"full"``: a sphere).  Discrete symmetries (a box with a square cross
section looks the same after 90° about z) are *measured* from the model cloud: each of the 24
rotations that permute the object-frame axes is kept when it maps the surface onto itself
(:func:`object_symmetry`).  The rotation error is the smallest angle over all equivalent poses.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.spatial import cKDTree

from karl.objects.spec import ObjectSpec
from karl.perception.model_points import ModelCloud, geometry_only_spec, model_cloud, sample_surface


def _axis_permutations() -> np.ndarray:
    """The 24 proper rotations mapping the coordinate axes onto (signed) coordinate axes."""
    import itertools

    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            R = np.zeros((3, 3))
            R[range(3), perm] = signs
            if np.linalg.det(R) > 0:
                out.append(R)
    return np.stack(out)


@dataclass(frozen=True)
class Symmetry:
    """Symmetries of an object: ``kind`` ("none" | "z" | "full") plus discrete rotations (G, 3, 3)
    (object frame; always includes the identity)."""

    kind: str
    discrete: np.ndarray


NO_SYMMETRY = Symmetry("none", np.eye(3)[None])


@lru_cache(maxsize=32)
def _measured_discrete(name: str, parts: tuple, render_mesh, kind: str) -> np.ndarray:
    spec = geometry_only_spec(name, parts, render_mesh)
    cloud = model_cloud(spec)
    Q, _ = sample_surface(spec, 1000, np.random.default_rng(12345))
    base = float(cloud.tree.query(Q)[0].mean())
    keep = []
    for R in _axis_permutations():
        if kind == "z" and abs(abs(R[2, 2]) - 1.0) > 1e-9:
            continue  # only flips of the symmetry axis matter on top of the continuous part
        d = float(cloud.tree.query(Q @ R.T)[0].mean())
        if d < 1.5 * base + 5e-4:
            keep.append(R)
    return np.stack(keep)


def object_symmetry(spec: ObjectSpec) -> Symmetry:
    """Declared continuous plus measured discrete symmetries of ``spec`` (cached)."""
    if spec.symmetric == "full":
        return Symmetry("full", np.eye(3)[None])
    return Symmetry(
        spec.symmetric, _measured_discrete(spec.name, tuple(spec.parts), spec.render_mesh, spec.symmetric)
    )


def translation_error(T_est: np.ndarray, T_gt: np.ndarray) -> np.ndarray:
    """|t_est − t_gt| (m) for poses (..., 4, 4)."""
    return np.linalg.norm(np.asarray(T_est)[..., :3, 3] - np.asarray(T_gt)[..., :3, 3], axis=-1)


def _angle(R: np.ndarray) -> np.ndarray:
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(c, -1.0, 1.0))


def rotation_error(T_est: np.ndarray, T_gt: np.ndarray, symmetry: Symmetry = NO_SYMMETRY) -> np.ndarray:
    """Smallest geodesic angle (rad) between the estimated and any equivalent true orientation.

    ``T_est``, ``T_gt``: (..., 4, 4) or (..., 3, 3).  For ``kind="z"`` only the object z axes are
    compared (up to the measured flips); ``"full"`` is always 0.
    """
    Re = np.asarray(T_est)[..., :3, :3]
    Rg = np.asarray(T_gt)[..., :3, :3]
    if symmetry.kind == "full":
        return np.zeros(Re.shape[:-2])
    if symmetry.kind == "z":
        ze, zg = Re[..., :, 2], Rg[..., :, 2]
        c = np.sum(ze * zg, axis=-1)
        flip = any(S[2, 2] < 0 for S in symmetry.discrete)
        if flip:
            c = np.abs(c)
        return np.arccos(np.clip(c, -1.0, 1.0))
    # R_gt S for every discrete symmetry S; error = min angle(Rg S, Re)
    RgS = np.einsum("...ij,gjk->...gik", Rg, symmetry.discrete)
    rel = np.einsum("...gji,...jk->...gik", RgS, Re)
    return _angle(rel).min(axis=-1)


def _apply(T: np.ndarray, P: np.ndarray) -> np.ndarray:
    return P @ T[:3, :3].T + T[:3, 3]


def add(T_est: np.ndarray, T_gt: np.ndarray, points: np.ndarray) -> float:
    """ADD: mean distance (m) between model points under the two poses."""
    return float(np.linalg.norm(_apply(T_est, points) - _apply(T_gt, points), axis=1).mean())


def add_s(T_est: np.ndarray, T_gt: np.ndarray, points: np.ndarray | ModelCloud, n: int = 500) -> float:
    """ADD-S: mean distance (m) from each model point under ``T_est`` to the closest model point
    under ``T_gt`` (symmetry-free closest-point version of ADD).  ``n`` query points against the
    full cloud, so the floor is the cloud's sampling spacing (≈ 1 mm for 2000 points on a 10 cm
    object)."""
    P = points.points if isinstance(points, ModelCloud) else np.asarray(points)
    Q = P[np.linspace(0, len(P) - 1, n).astype(int)] if len(P) > n else P
    tree = cKDTree(_apply(T_gt, P))
    return float(tree.query(_apply(T_est, Q))[0].mean())


def _log_rot(R: np.ndarray) -> np.ndarray:
    from karl.geometry import mat_to_quat, quat_to_rotvec

    return quat_to_rotvec(mat_to_quat(R))


def rotation_error_vector(
    T_est: np.ndarray, T_gt: np.ndarray, symmetry: Symmetry = NO_SYMMETRY
) -> np.ndarray:
    """Rotation vector (rad, frame of the poses' parent, e.g. camera) of the smallest rotation
    taking the closest equivalent true orientation to the estimate: ``log(R_est · (R_gt S)ᵀ)``.
    Its norm equals :func:`rotation_error`.  ``(..., 4, 4) -> (..., 3)``."""
    Re = np.asarray(T_est)[..., :3, :3]
    Rg = np.asarray(T_gt)[..., :3, :3]
    if symmetry.kind == "full":
        return np.zeros(Re.shape[:-2] + (3,))
    if symmetry.kind == "z":
        ze, zg = Re[..., :, 2], Rg[..., :, 2]
        if any(S[2, 2] < 0 for S in symmetry.discrete):
            zg = np.where((np.sum(ze * zg, -1) < 0)[..., None], -zg, zg)
        axis = np.cross(zg, ze)
        s = np.linalg.norm(axis, axis=-1, keepdims=True)
        ang = np.arctan2(s, np.sum(ze * zg, -1, keepdims=True))
        return np.where(s > 1e-12, axis / np.maximum(s, 1e-12) * ang, 0.0)
    RgS = np.einsum("...ij,gjk->...gik", Rg, symmetry.discrete)
    rel = np.einsum("...ij,...gkj->...gik", Re, RgS)  # R_est (R_gt S)^T
    best = _angle(rel).argmin(axis=-1)
    Rb = np.take_along_axis(rel, best[..., None, None, None], axis=-3)[..., 0, :, :]
    return _log_rot(Rb)
