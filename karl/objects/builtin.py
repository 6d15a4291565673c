"""Procedural generation of karl's built-in everyday objects.

Each object is built with trimesh from its own dimensions (metres), written as an OBJ
file and pushed through the same import pipeline as a user mesh
(:func:`karl.objects.registry.register_object`), so the built-ins exercise repair,
convex decomposition and mass properties exactly like ``karl register`` does.
:func:`generate_builtin` then samples and physics-verifies each object's grasp pool.

Dimensions and masses are those of common products (sources: typical retail items):

=============  =====================================  ======  =================================
name           size (mm)                              mass    notes
=============  =====================================  ======  =================================
coffee cup     Ø 60 (base) … Ø 82 (rim) × 90 + handle  0.30   ceramic, 6 mm wall, D-handle
milk carton    70 × 70 × 195 + gable to 222             1.05   1 l carton, full
soda can       Ø 66 × 122                               0.37   330 ml can, full
bottle         Ø 65 × 205 (neck Ø 28, cap)              0.53   0.5 l PET water bottle, full
cereal box     190 × 65 × 280                           0.45   thin side 65 mm
toy duck       ≈ 105 × 72 × 88                          0.08   rubber duck, irregular
=============  =====================================  ======  =================================
"""

from __future__ import annotations

import logging
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BuiltinObject:
    """Recipe of one built-in object: how to build its mesh and what to register."""

    name: str
    aliases: tuple[str, ...]
    mass: float  # kg
    make: Callable[[], trimesh.Trimesh]
    symmetric: str = "none"
    rgba: tuple[float, float, float, float] = (0.8, 0.8, 0.8, 1.0)


# ------------------------------------------------------------------ mesh builders


def _revolve(profile: list[tuple[float, float]], sections: int = 48) -> trimesh.Trimesh:
    """Solid of revolution about z of a (radius, height) polyline that starts and ends on the axis."""
    mesh = trimesh.creation.revolve(np.asarray(profile, float), sections=sections)
    mesh.merge_vertices()
    trimesh.repair.fix_normals(mesh)
    return mesh


def _tube(path: np.ndarray, half_w: float, half_t: float, n_sides: int = 12) -> trimesh.Trimesh:
    """Closed tube with an elliptic section (half widths ``half_w`` along y, ``half_t`` in-plane)
    swept along a polyline ``path`` (P, 3) lying in the xz plane; both ends are capped."""
    P = len(path)
    tang = np.gradient(path, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    y = np.array([0.0, 1.0, 0.0])
    nrm = np.cross(tang, y)  # in-plane normal
    ang = 2 * np.pi * np.arange(n_sides) / n_sides
    ring = np.cos(ang)[None, :, None] * half_t * nrm[:, None, :] + np.sin(ang)[None, :, None] * half_w * y
    verts = (path[:, None, :] + ring).reshape(-1, 3)
    faces = []
    for i in range(P - 1):
        for k in range(n_sides):
            a, b = i * n_sides + k, i * n_sides + (k + 1) % n_sides
            c, d = a + n_sides, b + n_sides
            faces += [[a, b, d], [a, d, c]]
    start, end = len(verts), len(verts) + 1
    verts = np.vstack([verts, path[0], path[-1]])
    for k in range(n_sides):
        faces.append([start, (k + 1) % n_sides, k])
        faces.append([end, (P - 1) * n_sides + k, (P - 1) * n_sides + (k + 1) % n_sides])
    mesh = trimesh.Trimesh(verts, np.asarray(faces), process=True)
    trimesh.repair.fix_normals(mesh)
    return mesh


def make_coffee_cup() -> trimesh.Trimesh:
    """Tapered ceramic cup (Ø 60 mm base, Ø 82 mm rim, 90 mm tall, 6 mm wall) with a D-handle."""
    r_base, r_rim, h, wall, floor = 0.030, 0.041, 0.090, 0.006, 0.008
    profile = [
        (0.0, 0.0), (r_base - 0.003, 0.0), (r_base, 0.003), (r_rim, h), (r_rim - wall, h),
        (r_base - wall + (r_rim - r_base) * floor / h, floor), (0.0, floor),
    ]
    body = _revolve(profile)
    # D-shaped handle in the xz plane on the +x side; its ends sink into the wall.
    z0, b, a = 0.048, 0.026, 0.026
    phi = np.linspace(-np.pi / 2, np.pi / 2, 17)
    r_at = lambda z: r_base + (r_rim - r_base) * z / h  # noqa: E731
    x_wall = r_at(z0) - 0.0035
    path = np.stack([x_wall + a * np.cos(phi), np.zeros_like(phi), z0 + b * np.sin(phi)], axis=1)
    handle = _tube(path, half_w=0.007, half_t=0.0045)
    return trimesh.util.concatenate([body, handle])


def make_milk_carton() -> trimesh.Trimesh:
    """1 l gable-top carton: 70 × 70 × 195 mm box and a gable rising to 222 mm (ridge along x)."""
    s, h, ridge = 0.070, 0.195, 0.222
    pts = [[x, y, z] for x in (-s / 2, s / 2) for y in (-s / 2, s / 2) for z in (0.0, h)]
    pts += [[x, 0.0, ridge] for x in (-s / 2, s / 2)]
    return trimesh.convex.convex_hull(np.asarray(pts))


def make_soda_can() -> trimesh.Trimesh:
    """330 ml can: Ø 66 mm, 122 mm tall, with the tapered neck and the bottom dome ring."""
    r, h = 0.033, 0.122
    profile = [
        (0.0, 0.004), (0.024, 0.0), (0.027, 0.0), (r, 0.008), (r, h - 0.012), (0.027, h - 0.002),
        (0.027, h), (0.0, h),
    ]
    return _revolve(profile)


def make_bottle() -> trimesh.Trimesh:
    """0.5 l water bottle: Ø 65 mm body 140 mm, shoulder to a Ø 28 mm neck, cap to 205 mm."""
    r, rn = 0.0325, 0.014
    profile = [
        (0.0, 0.0), (r - 0.004, 0.0), (r, 0.004), (r, 0.075), (r - 0.003, 0.085), (r, 0.095),
        (r, 0.140), (0.025, 0.165), (rn, 0.180), (rn, 0.186), (0.0155, 0.186), (0.0155, 0.205),
        (0.0, 0.205),
    ]
    return _revolve(profile)


def make_cereal_box() -> trimesh.Trimesh:
    """Cereal box 190 × 65 × 280 mm (thin side along y)."""
    box = trimesh.creation.box(extents=(0.190, 0.065, 0.280))
    box.apply_translation([0.0, 0.0, 0.140])
    return box


def make_toy_duck() -> trimesh.Trimesh:
    """Rubber duck: a star-shaped union of ellipsoids (body, head, beak, tail) on a flat bottom.

    For each direction ``d`` of an icosphere the radius is the far end of the union of
    the ray's intervals inside the ellipsoids, so the surface stays a closed 2-manifold.
    """
    sphere = trimesh.creation.icosphere(subdivisions=4)
    d = sphere.vertices / np.linalg.norm(sphere.vertices, axis=1, keepdims=True)
    # ellipsoids: centre (m) and semi-axes (m), in a frame whose origin is inside the body
    ells = [
        (np.array([0.0, 0.0, 0.0]), np.array([0.048, 0.036, 0.030])),  # body
        (np.array([0.022, 0.0, 0.040]), np.array([0.024, 0.023, 0.023])),  # head
        (np.array([0.046, 0.0, 0.036]), np.array([0.014, 0.010, 0.005])),  # beak
        (np.array([-0.044, 0.0, 0.014]), np.array([0.012, 0.012, 0.014])),  # tail
    ]
    r = np.zeros(len(d))
    for _ in range(2):  # a second pass lets lobes join through lobes added in the first
        for c, s in ells:
            # ray t*d inside the ellipsoid:  A t^2 - 2 B t + C <= 0
            A = np.sum((d / s) ** 2, axis=1)
            B = np.sum(d * c / s**2, axis=1)
            C = np.sum((c / s) ** 2) - 1.0
            disc = B**2 - A * C
            ok = disc > 0
            root = np.sqrt(np.clip(disc, 0.0, None))
            t_near, t_far = (B - root) / A, (B + root) / A
            joins = ok & (t_near <= r + 0.002)
            r = np.where(joins & (t_far > r), t_far, r)
    v = d * r[:, None]
    v[:, 2] = np.maximum(v[:, 2], -0.022)  # flat bottom so the duck stands upright
    mesh = trimesh.Trimesh(v, sphere.faces, process=True)
    trimesh.repair.fix_normals(mesh)
    return mesh


BUILTIN_OBJECTS: tuple[BuiltinObject, ...] = (
    BuiltinObject("coffee cup", ("mug", "cup"), 0.30, make_coffee_cup, "none", (0.92, 0.9, 0.85, 1.0)),
    BuiltinObject("milk carton", ("milk",), 1.05, make_milk_carton, "none", (0.95, 0.95, 0.97, 1.0)),
    BuiltinObject("soda can", ("can", "coke can"), 0.37, make_soda_can, "z", (0.8, 0.1, 0.1, 1.0)),
    BuiltinObject("bottle", ("water bottle",), 0.53, make_bottle, "z", (0.55, 0.75, 0.95, 1.0)),
    BuiltinObject("cereal box", ("cereal",), 0.45, make_cereal_box, "none", (0.95, 0.75, 0.15, 1.0)),
    BuiltinObject("toy duck", ("duck", "rubber duck"), 0.08, make_toy_duck, "none", (1.0, 0.85, 0.1, 1.0)),
)


def generate_builtin(
    out_dir: Path | None = None,
    *,
    names: tuple[str, ...] | None = None,
    n_grasps: int = 200,
    seed: int = 0,
    grasps: bool = True,
    progress: Callable[[str, int, int], None] | None = None,
) -> list[Path]:
    """(Re)generate the built-in objects (meshes, collision parts, metadata, grasp pools).

    Args:
        out_dir: target folder (default ``assets/objects`` of the repository).
        names: subset of built-in names to regenerate (default all).
        n_grasps: grasp candidates sampled and verified per object.
        seed: RNG seed for decomposition, keypoints and grasp sampling.
        grasps: also build the verified grasp pool.
        progress: optional ``(stage, done, total)`` callback.
    Returns:
        The object folders written.
    """
    from karl.grasping.pool import build_grasp_pool
    from karl.objects.registry import BUILTIN_DIR, register_object

    out_dir = Path(out_dir) if out_dir is not None else BUILTIN_DIR
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for recipe in BUILTIN_OBJECTS:
        if names is not None and recipe.name not in names:
            continue
        mesh = recipe.make()
        with tempfile.TemporaryDirectory() as tmp:
            src = Path(tmp) / f"{recipe.name.replace(' ', '_')}.obj"
            mesh.export(src)
            entry = register_object(
                src, name=recipe.name, aliases=recipe.aliases, mass=recipe.mass, units="m",
                registry=out_dir, force=True, symmetric=recipe.symmetric, rgba=recipe.rgba, seed=seed,
                check_conflicts=False,
            )
        if grasps:
            build_grasp_pool(entry, n=n_grasps, seed=seed, progress=progress)
        log.info("built-in object %r written to %s", recipe.name, entry.folder)
        written.append(entry.folder)
    return written


if __name__ == "__main__":  # python -m karl.objects.builtin [OUT_DIR]
    import sys

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    for folder in generate_builtin(Path(sys.argv[1]) if len(sys.argv) > 1 else None):
        print(folder)
