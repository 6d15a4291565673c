"""Model point clouds: surface points and outward normals sampled from an :class:`ObjectSpec`.

Registration and tracking align the observed depth with these points (object frame, m).
Parts are sampled area-weighted: boxes, cylinders and spheres analytically, meshes through
``trimesh.load(part.mesh_file)``.  The rendered surface of a multi-part object is the union of
its parts, so samples lying inside another part (convex decompositions overlap) are removed.
A spec with ``render_mesh`` is sampled on that mesh alone.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from karl.errors import KarlError
from karl.geometry import quat_to_mat
from karl.objects.spec import GeomPart, ObjectSpec

#: Surface points closer than this to another part's inside count as interior (m).
_INSIDE_MARGIN = 1e-4


@dataclass(frozen=True)
class ModelCloud:
    """Object surface samples, object frame.

    Attributes:
        points: (M, 3) m.
        normals: (M, 3) unit outward normals.
        tree: KD-tree over ``points`` (nearest-neighbour queries of ICP).
        diameter: largest extent of the cloud (bounding-box diagonal), m.
        radius: largest distance of a point from the origin, m.
    """

    points: np.ndarray
    normals: np.ndarray
    tree: cKDTree = field(repr=False)
    diameter: float
    radius: float


def _load_mesh(path: Path):
    import trimesh

    if path is None or not Path(path).is_file():
        raise KarlError(f"object mesh file not found: {path}")
    mesh = trimesh.load(str(path), force="mesh")
    if len(mesh.faces) == 0:
        raise KarlError(f"object mesh {path} has no faces")
    return mesh


def _sample_mesh(mesh, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    tri = mesh.triangles  # (F, 3, 3)
    area = mesh.area_faces
    if area.sum() <= 0:
        raise KarlError("object mesh has zero surface area")
    f = rng.choice(len(area), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    a, b, c = tri[f, 0], tri[f, 1], tri[f, 2]
    p = (1 - s)[:, None] * a + (s * (1 - r2))[:, None] * b + (s * r2)[:, None] * c
    return p, mesh.face_normals[f].copy()


def _sample_part_local(part: GeomPart, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Samples in the part's own frame."""
    if part.kind == "box":
        h = np.asarray(part.size, float)
        areas = np.array([h[1] * h[2], h[0] * h[2], h[0] * h[1]] * 2)
        face = rng.choice(6, size=n, p=areas / areas.sum())
        axis = face % 3
        sign = np.where(face < 3, 1.0, -1.0)
        p = (rng.random((n, 3)) * 2 - 1) * h
        p[np.arange(n), axis] = sign * h[axis]
        nrm = np.zeros((n, 3))
        nrm[np.arange(n), axis] = sign
        return p, nrm
    if part.kind == "cylinder":
        r, hl = float(part.size[0]), float(part.size[1])
        areas = np.array([2 * np.pi * r * 2 * hl, np.pi * r * r, np.pi * r * r])
        which = rng.choice(3, size=n, p=areas / areas.sum())
        phi = rng.random(n) * 2 * np.pi
        p = np.zeros((n, 3))
        nrm = np.zeros((n, 3))
        side = which == 0
        p[side] = np.column_stack(
            [r * np.cos(phi[side]), r * np.sin(phi[side]), (rng.random(side.sum()) * 2 - 1) * hl]
        )
        nrm[side] = np.column_stack([np.cos(phi[side]), np.sin(phi[side]), np.zeros(side.sum())])
        cap = ~side
        rr = r * np.sqrt(rng.random(cap.sum()))
        sgn = np.where(which[cap] == 1, 1.0, -1.0)
        p[cap] = np.column_stack([rr * np.cos(phi[cap]), rr * np.sin(phi[cap]), sgn * hl])
        nrm[cap] = np.column_stack([np.zeros(cap.sum()), np.zeros(cap.sum()), sgn])
        return p, nrm
    if part.kind == "sphere":
        r = float(part.size[0])
        v = rng.standard_normal((n, 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        return r * v, v
    if part.kind == "mesh":
        return _sample_mesh(_load_mesh(part.mesh_file), n, rng)
    raise KarlError(f"cannot sample surface of part kind {part.kind!r}")


def _part_area(part: GeomPart) -> float:
    if part.kind == "box":
        h = np.asarray(part.size, float)
        return float(8 * (h[0] * h[1] + h[1] * h[2] + h[0] * h[2]))
    if part.kind == "cylinder":
        r, hl = part.size[0], part.size[1]
        return float(2 * np.pi * r * 2 * hl + 2 * np.pi * r * r)
    if part.kind == "sphere":
        return float(4 * np.pi * part.size[0] ** 2)
    if part.kind == "mesh":
        return float(_load_mesh(part.mesh_file).area)
    raise KarlError(f"cannot sample surface of part kind {part.kind!r}")


def _inside_local(part: GeomPart, p: np.ndarray) -> np.ndarray:
    """Points (in the part frame) strictly inside the part (convex parts; meshes via their hull)."""
    m = _INSIDE_MARGIN
    if part.kind == "box":
        return np.all(np.abs(p) < np.asarray(part.size) - m, axis=1)
    if part.kind == "cylinder":
        r, hl = part.size[0], part.size[1]
        return (np.hypot(p[:, 0], p[:, 1]) < r - m) & (np.abs(p[:, 2]) < hl - m)
    if part.kind == "sphere":
        return np.linalg.norm(p, axis=1) < part.size[0] - m
    mesh = _load_mesh(part.mesh_file)
    if mesh.is_convex or not mesh.is_watertight:
        hull = mesh.convex_hull
        A = hull.face_normals
        b = np.einsum("ij,ij->i", A, hull.triangles[:, 0])
        return np.all(p @ A.T < b - m, axis=1)
    return mesh.contains(p) & (mesh.nearest.signed_distance(p) > m)


def _part_T(part: GeomPart) -> tuple[np.ndarray, np.ndarray]:
    return quat_to_mat(np.asarray(part.quat, float)), np.asarray(part.pos, float)


def sample_surface(spec: ObjectSpec, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n`` surface points and outward normals (object frame) of ``spec``'s rendered surface.

    Returns:
        points (n, 3) m, normals (n, 3) unit.
    """
    if n < 1:
        raise ValueError("n must be ≥ 1")
    parts = (GeomPart("mesh", mesh_file=spec.render_mesh),) if spec.render_mesh is not None else spec.parts
    if not parts:
        raise KarlError(f"object {spec.name!r} has no geometry parts")
    areas = np.array([_part_area(p) for p in parts])
    over = 3 * n if len(parts) > 1 else n
    counts = rng.multinomial(over, areas / areas.sum())
    pts, nrms = [], []
    poses = [_part_T(p) for p in parts]
    for i, (part, k) in enumerate(zip(parts, counts, strict=True)):
        if k == 0:
            continue
        p, nr = _sample_part_local(part, int(k), rng)
        R, t = poses[i]
        p = p @ R.T + t
        nr = nr @ R.T
        keep = np.ones(len(p), bool)
        for j, other in enumerate(parts):
            if j == i:
                continue
            Rj, tj = poses[j]
            keep &= ~_inside_local(other, (p - tj) @ Rj)
        pts.append(p[keep])
        nrms.append(nr[keep])
    P = np.concatenate(pts)
    N = np.concatenate(nrms)
    if len(P) == 0:
        raise KarlError(f"object {spec.name!r}: no surface sample survived the interior test")
    if len(P) > n:
        sel = rng.choice(len(P), size=n, replace=False)
        P, N = P[sel], N[sel]
    N = N / np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-12)
    return P, N


def geometry_only_spec(name: str, parts: tuple, render_mesh) -> ObjectSpec:
    """An ObjectSpec carrying only geometry (for cached, hashable lookups by parts)."""
    return ObjectSpec(
        name=name, parts=parts, mass=1.0, rest_height=0.0, extent=(0.0, 0.0, 0.0),
        T_obj_grasp=np.zeros((0, 4, 4)), render_mesh=render_mesh,
    )


@lru_cache(maxsize=32)
def _cached_cloud(name: str, parts: tuple, render_mesh, n: int, seed: int) -> ModelCloud:
    spec = geometry_only_spec(name, parts, render_mesh)
    P, N = sample_surface(spec, n, np.random.default_rng(seed))
    P.setflags(write=False)
    N.setflags(write=False)
    return ModelCloud(
        points=P,
        normals=N,
        tree=cKDTree(P),
        diameter=float(np.linalg.norm(P.max(0) - P.min(0))),
        radius=float(np.linalg.norm(P, axis=1).max()),
    )


def model_cloud(spec: ObjectSpec, n: int = 2000, seed: int = 0) -> ModelCloud:
    """The (cached, deterministic) model cloud of ``spec`` with its KD-tree."""
    return _cached_cloud(spec.name, tuple(spec.parts), spec.render_mesh, int(n), int(seed))
