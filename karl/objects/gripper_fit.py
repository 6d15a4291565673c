"""Does an object fit the gripper somewhere?  The registry's import-time size check.

An object is accepted when some pair of nearly opposite surface points is closer than the
gripper's opening: from area-weighted surface samples ``p1`` (outward normal ``n1``) a ray
goes into the object along ``-n1``; its exit point ``p2`` (normal ``n2``) forms a pair when
``|p2 - p1| <= max_width`` and ``n2`` lies within the friction cone (μ = 1, 45°) of the ray.
This is a coarse, generous test (the grasp sampler in :mod:`karl.grasping.sampling` is the
strict one); it only refuses objects that no parallel-jaw grasp could span, e.g. a 20 cm cube.
Units: metres, mesh frame.
"""

from __future__ import annotations

import numpy as np
import trimesh

from karl.objects.mesh_import import MeshImportError
from karl.objects.raycast import MeshRaycaster

#: Friction coefficient of the cone test (generous on purpose: this only screens out objects).
FIT_FRICTION = 1.0
#: Ray start inside the surface (m), so the ray does not hit its own face.
_EPS = 1e-4


def narrowest_width(
    mesh: trimesh.Trimesh, max_width: float, *, n_points: int = 1500, seed: int = 0
) -> float:
    """Narrowest antipodal width (m) of ``mesh`` from ``n_points`` samples; ``inf`` if none ≤ ``max_width``."""
    caster = MeshRaycaster(mesh)
    pts, face = trimesh.sample.sample_surface(mesh, n_points, seed=seed)
    d = -np.asarray(mesh.face_normals[face])
    dist, n2 = caster.cast(pts + _EPS * d, d, max_width)
    ok = np.isfinite(dist) & (np.sum(n2 * d, axis=1) >= np.cos(np.arctan(FIT_FRICTION)))
    return float(dist[ok].min() + _EPS) if ok.any() else float("inf")


def check_fits_gripper(
    mesh: trimesh.Trimesh, max_width: float, *, name: str = "mesh", n_points: int = 1500
) -> None:
    """Raise :class:`MeshImportError` when no antipodal pair of ``mesh`` is narrower than ``max_width`` (m)."""
    if not np.isfinite(narrowest_width(mesh, max_width, n_points=n_points)):
        ext = 1000 * (mesh.bounds[1] - mesh.bounds[0])
        raise MeshImportError(
            f"{name}: too large for the 2F-85: no antipodal contact pair narrower than "
            f"{1000 * max_width:.0f} mm "
            f"(size {ext[0]:.0f} × {ext[1]:.0f} × {ext[2]:.0f} mm)"
        )
