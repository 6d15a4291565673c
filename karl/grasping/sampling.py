"""Antipodal grasp sampling for the 2F-85 on an object mesh (replaces Contact-GraspNet).

Algorithm (:class:`AntipodalSampler`):

1. Sample surface points ``p1`` (area-weighted) with outward face normals ``n1``.
2. Cast a ray from just inside ``p1`` along ``d`` = ``-n1`` tilted at random inside half the
   friction cone; its first hit (from inside) is the opposite contact ``p2`` with normal ``n2``.
3. Keep the pair when both contacts lie in the friction cone about the grasp axis
   (``angle(-n1, d) <= atan(mu)`` and ``angle(n2, d) <= atan(mu)``), the width ``|p2 - p1|``
   lies in ``[min_width, max_opening - width_margin]`` and nothing else of the object lies on
   the axis where the pads come in from outside.
4. Around each pair, TCP frames with x = the grasp axis and z (approach) at sampled angles
   about it; the TCP is placed so the contact centre meets the pad centre at the closed width
   (optionally deeper into the hand).
5. Candidates are visited in score-weighted random order (weighted sampling without
   replacement); one is kept when it is not within ``nms_pos`` / ``nms_rot`` of a kept one
   (SE(3) non-maximum suppression, symmetric under the gripper's 180° flip about z) and the
   open gripper collides neither with the object nor with the table (object upright) at the
   grasp and along its approach (:meth:`GripperRig.grasp_collides`).

Scores in [0, 1]: the mean of the two friction-cone alignments and of a torque term
``exp(-r / torque_length)``, ``r`` being the distance of the centre of mass from the grasp axis.

Ray casting uses MuJoCo's ``mj_rayMesh`` (:class:`karl.objects.raycast.MeshRaycaster`, BVH over the mesh triangles).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import mujoco
import numpy as np
import trimesh

from karl.objects.gripper_fit import check_fits_gripper as max_antipodal_check  # noqa: F401 - moved, re-exported
from karl.objects.raycast import MeshRaycaster
from karl.objects.spec import ObjectSpec


@dataclass(frozen=True)
class GraspSet:
    """Grasp candidates in the object frame.

    Attributes:
        T_obj_grasp: (G, 4, 4) TCP poses (z approach, x closing).
        width: (G,) object width between the contacts (m).
        score: (G,) analytic quality in [0, 1].
        contacts: (G, 2, 3) contact points (m, object frame).
    """

    T_obj_grasp: np.ndarray
    width: np.ndarray
    score: np.ndarray
    contacts: np.ndarray

    def __len__(self) -> int:
        return len(self.width)

    def subset(self, idx: np.ndarray) -> GraspSet:
        return GraspSet(self.T_obj_grasp[idx], self.width[idx], self.score[idx], self.contacts[idx])


@runtime_checkable
class GraspGenerator(Protocol):
    """Anything that proposes grasps for an object: the antipodal sampler here, Contact-GraspNet
    (on a rendered point cloud of the mesh) on a machine that can run it."""

    def generate(self, obj: ObjectSpec, mesh: trimesh.Trimesh, n: int, rng: np.random.Generator) -> GraspSet:
        """Up to ``n`` collision-free grasp candidates, best first."""
        ...


@dataclass(frozen=True)
class SamplerConfig:
    """Antipodal sampler parameters (m, rad unless named otherwise)."""

    friction: float = 0.4  # friction coefficient of the cone test (conservative vs the sim's 1.0 / 1.5)
    min_width: float = 0.010  # narrowest width (m): above the outcome detector's hold_min_opening (6 mm)
    width_margin: float = 0.012  # max width = max_opening - width_margin (room for ±5 mm pose error)
    n_surface: int = 1500  # surface points per round
    max_rounds: int = 8
    n_approach: int = 6  # approach angles per antipodal pair
    depth_offsets: tuple[float, ...] = (0.0, -0.006)  # contact position along the pad (- = deeper)
    approach_offsets: tuple[float, ...] = (0.0, 0.02, 0.05, 0.1)  # collision check while approaching
    nms_pos: float = 0.006  # m
    nms_rot_deg: float = 12.0
    torque_length: float = 0.04  # m
    table: bool = True  # reject grasps that hit the table with the object upright
    max_approach_up_deg: float = 10.0  # object upright: approach at most this far above horizontal

    def validate(self) -> None:
        if self.friction <= 0 or self.min_width <= 0 or self.n_surface <= 0 or self.n_approach <= 0:
            raise ValueError("friction, min_width, n_surface and n_approach must be positive")


def _random_in_cone(axis: np.ndarray, half_angle: float, rng: np.random.Generator) -> np.ndarray:
    """Unit vectors (R, 3) uniform in solid angle within ``half_angle`` of ``axis`` (R, 3)."""
    R = len(axis)
    cos_t = 1 - rng.random(R) * (1 - np.cos(half_angle))
    sin_t = np.sqrt(1 - cos_t**2)
    phi = rng.random(R) * 2 * np.pi
    u, v = _perp_basis(axis)
    return cos_t[:, None] * axis + sin_t[:, None] * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v)


def _perp_basis(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (R, 3) completing unit vectors ``a`` (R, 3) to right-handed bases."""
    helper = np.where(np.abs(a[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    u = np.cross(a, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(a, u)
    return u, v


@dataclass(frozen=True)
class AntipodalPairs:
    p1: np.ndarray  # (P, 3)
    p2: np.ndarray  # (P, 3)
    axis: np.ndarray  # (P, 3) unit, from p1 to p2
    align: np.ndarray  # (P,) mean cosine of the contact normals with the axis

    @property
    def width(self) -> np.ndarray:
        return np.linalg.norm(self.p2 - self.p1, axis=1)


def _far_contact(
    caster: MeshRaycaster, p1: np.ndarray, d: np.ndarray, max_width: float, max_opening: float | None,
    min_width: float = 0.0, max_crossings: int = 8,
) -> tuple[float, np.ndarray]:
    """Walk the ray ``p1 + t d`` through the object and return the opposite contact.

    The contact is the first exit point (face normal along ``d``) at least ``min_width`` from
    ``p1`` after which the ray stays outside the object for the free length a pad needs to
    come in from the open position; cavities in between (a cup's inside) are crossed, so a
    cup is grasped across its whole body.  Returns (width, normal) or (inf, 0).
    """
    eps = 1e-4
    origin, travelled = p1 + eps * d, eps
    m, dat, n = caster.model, caster.data, caster._n
    for _ in range(max_crossings):
        t = mujoco.mj_rayMesh(m, dat, 0, origin, d, n)
        if t < 0:
            return np.inf, np.zeros(3)
        w = travelled + t
        if w > max_width:
            return np.inf, np.zeros(3)
        hit, nrm = origin + t * d, n.copy()
        if nrm @ d > 0 and w >= min_width:  # leaving the material
            if max_opening is None:
                return w, nrm
            free = 0.5 * (max_opening - w) + 0.005
            t2 = mujoco.mj_rayMesh(m, dat, 0, hit + eps * d, d, n)
            if t2 < 0 or t2 > free:
                return w, nrm
            origin, travelled = hit + (t2 + 2 * eps) * d, w + t2 + 2 * eps  # re-enter and go on
        else:
            origin, travelled = hit + eps * d, w + eps
    return np.inf, np.zeros(3)


def antipodal_pairs(
    mesh: trimesh.Trimesh,
    caster: MeshRaycaster,
    n_points: int,
    rng: np.random.Generator,
    *,
    friction: float,
    max_width: float,
    min_width: float = 0.0,
    max_opening: float | None = None,
) -> AntipodalPairs:
    """Antipodal contact pairs found from ``n_points`` surface samples (see module docstring).

    With ``max_opening``, the pads' way in from the open gripper must be free of the object on
    both sides (cavities in between are fine: a cup is grasped across its whole body).
    """
    eps = 1e-4
    pts, face = trimesh.sample.sample_surface(mesh, n_points, seed=int(rng.integers(1 << 31)))
    n1 = np.asarray(mesh.face_normals[face])
    cone = np.arctan(friction)
    cos_lim = np.cos(cone)
    d = _random_in_cone(-n1, 0.5 * cone, rng)
    c1 = np.sum(-n1 * d, axis=1)
    w = np.full(n_points, np.inf)
    n2 = np.zeros((n_points, 3))
    for i in np.where(c1 >= cos_lim)[0]:
        w[i], n2[i] = _far_contact(caster, pts[i], d[i], max_width, max_opening, min_width)
    c2 = np.sum(n2 * d, axis=1)
    ok = np.isfinite(w) & (w >= min_width) & (w <= max_width) & (c1 >= cos_lim) & (c2 >= cos_lim)
    idx = np.where(ok)[0]
    p1, dd = pts[idx], d[idx]
    p2 = p1 + w[idx, None] * dd
    if max_opening is not None and len(idx):
        # p1's side: the pad must come in from the open position without touching the object
        back, _ = caster.cast(p1 - eps * dd, -dd, 0.5 * (max_opening - w[idx]) + 0.005)
        clear = ~np.isfinite(back)
        idx, p1, p2, dd = idx[clear], p1[clear], p2[clear], dd[clear]
    return AntipodalPairs(p1, p2, dd, 0.5 * (c1[idx] + c2[idx]))


def grasp_frames(
    pairs: AntipodalPairs,
    rig,
    rng: np.random.Generator,
    cfg: SamplerConfig,
    com: np.ndarray,
) -> GraspSet:
    """TCP frames around each antipodal pair (``n_approach`` angles × ``depth_offsets``)."""
    P = len(pairs.width)
    if P == 0:
        return GraspSet(np.zeros((0, 4, 4)), np.zeros(0), np.zeros(0), np.zeros((0, 2, 3)))
    x = pairs.axis
    u, v = _perp_basis(x)
    centre = 0.5 * (pairs.p1 + pairs.p2)
    w = pairs.width
    dz = rig.pad_centre_offset(w)  # (P,)
    r_torque = np.linalg.norm(np.cross(com - centre, x), axis=1)
    base_score = 0.5 * pairs.align + 0.5 * np.exp(-r_torque / cfg.torque_length)
    A, D = cfg.n_approach, len(cfg.depth_offsets)
    theta = (rng.random((P, 1)) + np.arange(A)[None, :]) * (2 * np.pi / A)  # (P, A)
    z = np.cos(theta)[..., None] * u[:, None] + np.sin(theta)[..., None] * v[:, None]  # (P, A, 3)
    xx = np.broadcast_to(x[:, None], z.shape)
    y = np.cross(z, xx)
    R = np.stack([xx, y, z], axis=-1)  # columns x, y, z: (P, A, 3, 3)
    offs = np.asarray(cfg.depth_offsets)
    pos = centre[:, None, None] - (dz[:, None, None, None] + offs[None, None, :, None]) * z[:, :, None]  # (P,A,D,3)
    T = np.zeros((P, A, D, 4, 4))
    T[..., :3, :3] = R[:, :, None]
    T[..., :3, 3] = pos
    T[..., 3, 3] = 1.0
    # deeper grasps resist torque better: a small bonus
    depth_bonus = 0.05 * np.clip(-offs / 0.01, 0, 1)
    score = np.clip(base_score[:, None, None] + depth_bonus[None, None, :], 0, 1) * np.ones((P, A, D))
    contacts = np.stack([pairs.p1, pairs.p2], axis=1)
    return GraspSet(
        T.reshape(-1, 4, 4),
        np.repeat(w, A * D),
        score.reshape(-1),
        np.repeat(contacts, A * D, axis=0),
    )


def _se3_close(T: np.ndarray, kept_T: np.ndarray, pos_tol: float, rot_tol: float) -> bool:
    """Whether ``T`` lies within the tolerances of any of ``kept_T`` (K, 4, 4), flip-symmetric."""
    if len(kept_T) == 0:
        return False
    dp = np.linalg.norm(kept_T[:, :3, 3] - T[:3, 3], axis=1)
    near = dp < pos_tol
    if not np.any(near):
        return False
    Rk = kept_T[near, :3, :3]
    # trace(R_a^T R_b) and with the flip: angle = arccos((tr - 1) / 2)
    M = np.einsum("kji,jl->kil", Rk, T[:3, :3])
    tr = np.trace(M, axis1=1, axis2=2)
    tr_flip = -M[:, 0, 0] - M[:, 1, 1] + M[:, 2, 2]
    ang = np.arccos(np.clip((np.maximum(tr, tr_flip) - 1) / 2, -1, 1))
    return bool(np.any(ang < rot_tol))


class AntipodalSampler:
    """The :class:`GraspGenerator` of karl: antipodal pairs + collision-free TCP frames."""

    def __init__(self, cfg: SamplerConfig | None = None, rig=None) -> None:
        self.cfg = cfg or SamplerConfig()
        self.rig = rig

    def generate(
        self,
        obj: ObjectSpec,
        mesh: trimesh.Trimesh,
        n: int,
        rng: np.random.Generator,
        progress: Callable[[int, int], None] | None = None,
    ) -> GraspSet:
        from karl.grasping.gripper_rig import GripperRig

        cfg = self.cfg
        rig = self.rig or GripperRig(obj)
        self.rig = rig
        caster = MeshRaycaster(mesh)
        max_width = rig.geo.max_opening - cfg.width_margin
        com = np.asarray(obj.com, float)
        kept: list[int] = []
        kept_T = np.zeros((0, 4, 4))
        pool: list[GraspSet] = []
        for _ in range(cfg.max_rounds):
            pairs = antipodal_pairs(mesh, caster, cfg.n_surface, rng, friction=cfg.friction,
                                    max_width=max_width, min_width=cfg.min_width,
                                    max_opening=rig.geo.max_opening)
            cand = grasp_frames(pairs, rig, rng, cfg, com)
            cand = cand.subset(np.where(cand.T_obj_grasp[:, 2, 2] <= np.sin(np.deg2rad(cfg.max_approach_up_deg)))[0])
            if len(cand) == 0:
                continue
            # weighted sampling without replacement (Efraimidis-Spirakis): key = u^(1/score)
            key = np.log(rng.random(len(cand))) / np.maximum(cand.score, 1e-6)
            order = np.argsort(-key)
            chosen = []
            rot_tol = np.deg2rad(cfg.nms_rot_deg)
            for i in order:
                T = cand.T_obj_grasp[i]
                if _se3_close(T, kept_T, cfg.nms_pos, rot_tol):
                    continue
                if rig.grasp_collides(T, approach_offsets=cfg.approach_offsets, table=cfg.table):
                    continue
                chosen.append(i)
                kept_T = np.concatenate([kept_T, T[None]])
                if progress is not None:
                    progress(len(kept_T), n)
                if len(kept_T) >= n:
                    break
            pool.append(cand.subset(np.asarray(chosen, int)))
            kept += chosen
            if len(kept_T) >= n:
                break
        if not pool:
            return GraspSet(np.zeros((0, 4, 4)), np.zeros(0), np.zeros(0), np.zeros((0, 2, 3)))
        out = GraspSet(
            np.concatenate([p.T_obj_grasp for p in pool]),
            np.concatenate([p.width for p in pool]),
            np.concatenate([p.score for p in pool]),
            np.concatenate([p.contacts for p in pool]),
        )
        best = np.argsort(-out.score, kind="stable")
        return out.subset(best[:n])
