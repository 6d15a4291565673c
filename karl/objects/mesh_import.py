"""Mesh import for the object registry: load, repair, units, frame, collision model, mass, keypoints.

Pipeline (:func:`import_mesh`):

1. **load** OBJ, STL, PLY, GLB/GLTF or OFF with trimesh (a scene is flattened with its
   node transforms); a missing, unreadable, empty or non-finite mesh is a
   :class:`MeshImportError`.
2. **units**: ``units`` (mm, cm, m) or ``scale`` multiply the vertices into metres.  With
   neither, a mesh whose largest extent exceeds :data:`MAX_METRES_EXTENT` is refused as
   "looks like millimetres" instead of being silently imported 1000 times too large.
3. **repair**: merge duplicate vertices, drop degenerate and duplicate faces, fill small
   holes, make winding and normals consistent (outwards).  A mesh that is still flat or
   has no volume is refused as degenerate.  So is an object outside the task's envelope
   (:data:`LONGEST_SIDE_RANGE`, :data:`MIN_SHORTEST_SIDE`, :data:`MASS_RANGE`).
4. **frame**: the ``up`` axis of the file becomes +z; the object frame origin is the
   **centre of the axis-aligned bounding box** (as for the simulator's primitives), so
   ``extent`` is symmetric and ``rest_height ≈ extent[2]`` (measured on the collision parts).
5. **collision model**: approximate convex decomposition with CoACD for each connected
   component that is not already convex (hull volume within :data:`CONVEX_TOLERANCE` of
   the component's volume); the component's convex hull is the fallback when CoACD
   fails or returns nothing.
6. **mass**: ``mass`` if given, else ``density × volume``; centre of mass and inertia from
   the (watertight) mesh, otherwise from the union of the convex parts; each part gets
   the share of the mass proportional to its volume.
7. **keypoints**: the origin plus :data:`N_SURFACE_KEYPOINTS` surface points spread by
   farthest-point sampling.
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from karl.errors import KarlError

log = logging.getLogger(__name__)

SUPPORTED_SUFFIXES = (".obj", ".stl", ".ply", ".glb", ".gltf", ".off")
UNITS = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}
UP_AXES = ("x", "y", "z", "-x", "-y", "-z")
#: Largest extent (m) accepted for a mesh imported without ``units``/``scale``.
MAX_METRES_EXTENT = 1.5
#: Smallest extent (m) on every axis of a non-degenerate object (0.5 mm).
MIN_EXTENT = 5e-4
#: Object envelope of the task (m): the longest side must lie in this range (a wrist camera 0.2-0.6 m away keeps
#: the object in view, and it stays a hand-sized household item like the built-ins, 90-280 mm) ...
LONGEST_SIDE_RANGE = (0.02, 0.35)
#: ... and the shortest side must reach this (m): thinner is a sheet the 2F-85's pads cannot close on.
MIN_SHORTEST_SIDE = 0.005
#: Mass range (kg) of an object: from a paper cup to about twice the heaviest built-in (milk carton, 1.05 kg),
#: well inside the UR5e's 5 kg payload and what the physics grasp verification lifts and shakes.
MASS_RANGE = (0.005, 2.0)
#: Default density (kg/m³) when no mass is given: a mix of filled and empty household items.
DEFAULT_DENSITY = 500.0
#: A component is treated as convex when its hull volume is within this fraction of its volume.
CONVEX_TOLERANCE = 0.03
#: Convex parts with less volume than this fraction of the object's are dropped.
MIN_PART_FRACTION = 1e-3
N_SURFACE_KEYPOINTS = 8


class MeshImportError(KarlError):
    """A mesh file cannot be imported as an object (missing, unreadable, degenerate, wrong units ...)."""


@dataclass
class RepairReport:
    """What :func:`repair_mesh` changed."""

    merged_vertices: int = 0
    removed_faces: int = 0
    filled_holes: bool = False
    watertight: bool = False
    winding_fixed: bool = False


@dataclass
class MassProperties:
    """Mass (kg), centre of mass (m, object frame), inertia about the COM (kg m²) and per-part masses."""

    mass: float
    com: np.ndarray  # (3,)
    inertia: np.ndarray  # (3, 3)
    volume: float  # m³
    part_masses: np.ndarray  # (P,)


@dataclass
class ImportedMesh:
    """A mesh ready for the registry: visual mesh and convex parts in the object frame (metres)."""

    visual: trimesh.Trimesh
    parts: list[trimesh.Trimesh]
    mass: MassProperties
    keypoints: np.ndarray  # (K, 3)
    scale: float
    extent: np.ndarray  # (3,) half extents
    decomposition: str  # "coacd", "hull", "convex" or a mix "coacd+hull"
    repair: RepairReport = field(default_factory=RepairReport)
    T_src_obj: np.ndarray = field(default_factory=lambda: np.eye(4))  # object frame in the source file (scaled)

    @property
    def rest_height(self) -> float:
        """Height (m) of the object-frame origin (bbox centre) above the table when upright.

        Measured on the collision parts, which the object stands on in MuJoCo (CoACD may
        shave a millimetre off the visual mesh's bottom); ``≈ extent[2]``.
        """
        return float(-min(p.bounds[0, 2] for p in self.parts))


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_mesh(path: str | Path) -> trimesh.Trimesh:
    """Read a mesh file into one triangle mesh (no processing yet)."""
    path = Path(path)
    if not path.exists():
        raise MeshImportError(f"mesh file not found: {path}")
    if not path.is_file():
        raise MeshImportError(f"not a file: {path}")
    suffix = path.suffix.lower()
    if suffix not in SUPPORTED_SUFFIXES:
        raise MeshImportError(
            f"{path.name}: unsupported mesh format {suffix or '(none)'!r}; supported: {', '.join(SUPPORTED_SUFFIXES)}"
        )
    try:
        loaded = trimesh.load(path, file_type=suffix[1:], force="mesh", process=False)
    except Exception as e:  # trimesh raises many types for bad files
        raise MeshImportError(f"{path.name}: not a readable {suffix[1:].upper()} mesh ({type(e).__name__}: {e})") from None
    if isinstance(loaded, trimesh.Scene):  # pragma: no cover - force="mesh" flattens scenes
        loaded = loaded.to_mesh()
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0 or len(loaded.vertices) == 0:
        raise MeshImportError(f"{path.name}: the file holds no triangles (empty or not a mesh)")
    v = np.asarray(loaded.vertices)
    if not np.all(np.isfinite(v)):
        bad = int(np.sum(~np.all(np.isfinite(v), axis=1)))
        raise MeshImportError(f"{path.name}: {bad} vertices are NaN or infinite")
    return trimesh.Trimesh(vertices=v.astype(float), faces=np.asarray(loaded.faces), process=False)


def resolve_scale(units: str | None, scale: float | None) -> float | None:
    """Metres per file unit from ``units`` or ``scale`` (mutually exclusive); ``None`` if neither."""
    if units is not None and scale is not None:
        raise MeshImportError("give either units or scale, not both")
    if units is not None:
        if units not in UNITS:
            raise MeshImportError(f"unknown units {units!r}; allowed: {', '.join(UNITS)}")
        return UNITS[units]
    if scale is not None:
        if not np.isfinite(scale) or scale <= 0:
            raise MeshImportError(f"scale must be a positive number (got {scale})")
        return float(scale)
    return None


def repair_mesh(mesh: trimesh.Trimesh, name: str = "mesh") -> tuple[trimesh.Trimesh, RepairReport]:
    """Merge vertices, drop degenerate/duplicate faces, fill small holes, fix winding and normals."""
    report = RepairReport()
    mesh = mesh.copy()
    nv = len(mesh.vertices)
    nf = len(mesh.faces)
    mesh.merge_vertices()
    mesh.update_faces(mesh.nondegenerate_faces(height=1e-9))
    mesh.update_faces(mesh.unique_faces())
    mesh.remove_unreferenced_vertices()
    report.merged_vertices = nv - len(mesh.vertices)
    report.removed_faces = nf - len(mesh.faces)
    if len(mesh.faces) < 4:
        raise MeshImportError(f"{name}: degenerate mesh: {len(mesh.faces)} valid triangles left after repair")
    if not mesh.is_watertight:
        report.filled_holes = bool(trimesh.repair.fill_holes(mesh))
    report.winding_fixed = not mesh.is_winding_consistent
    trimesh.repair.fix_normals(mesh)
    report.watertight = bool(mesh.is_watertight)
    return mesh, report


def _up_rotation(up: str) -> np.ndarray:
    """Rotation (3, 3) taking the file's ``up`` axis to +z."""
    if up not in UP_AXES:
        raise MeshImportError(f"unknown up axis {up!r}; allowed: {', '.join(UP_AXES)}")
    sign = -1.0 if up.startswith("-") else 1.0
    axis = {"x": 0, "y": 1, "z": 2}[up[-1]]
    src = np.zeros(3)
    src[axis] = sign
    z = np.array([0.0, 0.0, 1.0])
    if np.allclose(src, z):
        return np.eye(3)
    if np.allclose(src, -z):
        return np.diag([1.0, -1.0, -1.0])
    return trimesh.geometry.align_vectors(src, z)[:3, :3]


def _hull(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    return trimesh.convex.convex_hull(mesh.vertices)


def _volume(mesh: trimesh.Trimesh) -> float:
    return float(abs(mesh.volume)) if mesh.is_watertight else float(_hull(mesh).volume)


def convex_decomposition(
    mesh: trimesh.Trimesh,
    *,
    max_parts: int = 16,
    threshold: float = 0.04,
    seed: int = 0,
) -> tuple[list[trimesh.Trimesh], str]:
    """Convex parts covering ``mesh``: CoACD per non-convex component, hull fallback.

    Args:
        mesh: repaired mesh in metres.
        max_parts: CoACD's hull budget for the whole mesh (split over components by volume).
        threshold: CoACD concavity threshold (smaller = more parts, tighter fit).
        seed: CoACD seed.
    Returns:
        The parts and which methods produced them (``"convex"``, ``"coacd"``, ``"hull"``, joined by ``+``).
    """
    comps = mesh.split(only_watertight=False) if len(mesh.faces) else []
    comps = [c for c in comps if len(c.faces) >= 4] or [mesh]
    vols = np.array([_volume(c) for c in comps])
    total = max(vols.sum(), 1e-12)
    parts: list[trimesh.Trimesh] = []
    methods: set[str] = set()
    for comp, vol in zip(comps, vols):
        if vol < MIN_PART_FRACTION * total:
            continue
        hull = _hull(comp)
        if comp.is_watertight and hull.volume <= (1.0 + CONVEX_TOLERANCE) * vol:
            parts.append(hull)
            methods.add("convex")
            continue
        budget = max(2, int(round(max_parts * vol / total)))
        got = _coacd(comp, budget, threshold, seed)
        if got:
            parts.extend(got)
            methods.add("coacd")
        else:
            parts.append(hull)
            methods.add("hull")
    if not parts:
        raise MeshImportError("convex decomposition produced no parts")
    pv = np.array([p.volume for p in parts])
    keep = pv >= MIN_PART_FRACTION * pv.sum()
    parts = [p for p, k in zip(parts, keep) if k]
    order = ("convex", "coacd", "hull")
    return parts, "+".join(m for m in order if m in methods)


def _coacd(comp: trimesh.Trimesh, max_parts: int, threshold: float, seed: int) -> list[trimesh.Trimesh]:
    try:
        import coacd
    except ImportError:  # pragma: no cover - coacd is a dependency
        log.warning("coacd is not installed; using the convex hull")
        return []
    try:
        coacd.set_log_level("error")
        cm = coacd.Mesh(np.asarray(comp.vertices, float), np.asarray(comp.faces, np.int64))
        result = coacd.run_coacd(cm, threshold=threshold, max_convex_hull=max_parts, seed=seed, max_ch_vertex=48,
                                 decimate=True,
                                 preprocess_resolution=40, resolution=2000, mcts_iterations=100)
    except Exception as e:  # noqa: BLE001 - any CoACD failure falls back to the hull
        log.warning("coacd failed (%s); using the convex hull", e)
        return []
    out = []
    for v, f in result:
        try:
            h = trimesh.convex.convex_hull(np.asarray(v))
        except Exception:  # noqa: BLE001 - a flat sliver: skip it
            continue
        if h.volume > 0:
            out.append(h)
    return out


def mass_properties(
    mesh: trimesh.Trimesh,
    parts: list[trimesh.Trimesh],
    *,
    mass: float | None = None,
    density: float | None = None,
) -> MassProperties:
    """Mass, centre of mass and inertia (about the COM) of the object.

    The watertight mesh gives the exact solid; otherwise the union of the convex parts
    (overlaps counted twice) stands in for it.  Part masses are proportional to part volume.
    """
    if mass is not None and (not np.isfinite(mass) or mass <= 0):
        raise MeshImportError(f"mass must be a positive number of kg (got {mass})")
    density = DEFAULT_DENSITY if density is None else float(density)
    if density <= 0:
        raise MeshImportError(f"density must be positive (got {density})")
    part_vol = np.array([p.volume for p in parts])
    if mesh.is_watertight and mesh.volume > 0:
        vol = float(mesh.volume)
        com = np.asarray(mesh.center_mass, float)
        I_unit = np.asarray(mesh.moment_inertia, float) / max(mesh.density, 1e-12) / vol  # per kg
    else:
        vol = float(part_vol.sum())
        com = np.sum([p.center_mass * p.volume for p in parts], axis=0) / vol
        I_unit = np.zeros((3, 3))
        for p in parts:
            d = p.center_mass - com
            Ip = np.asarray(p.moment_inertia, float) / max(p.density, 1e-12)  # density-1 inertia
            I_unit += Ip + p.volume * (np.dot(d, d) * np.eye(3) - np.outer(d, d))
        I_unit /= vol
    m = float(mass) if mass is not None else density * vol
    return MassProperties(
        mass=m, com=com, inertia=I_unit * m, volume=vol, part_masses=m * part_vol / part_vol.sum()
    )


def surface_keypoints(mesh: trimesh.Trimesh, k: int = N_SURFACE_KEYPOINTS, seed: int = 0) -> np.ndarray:
    """Object keypoints (k + 1, 3): the origin and ``k`` farthest-point-sampled surface points."""
    rng = np.random.default_rng(seed)
    pts, _ = trimesh.sample.sample_surface(mesh, 2000, seed=int(rng.integers(1 << 31)))
    chosen = [int(np.argmax(np.linalg.norm(pts, axis=1)))]
    d = np.linalg.norm(pts - pts[chosen[0]], axis=1)
    for _ in range(k - 1):
        i = int(np.argmax(d))
        chosen.append(i)
        d = np.minimum(d, np.linalg.norm(pts - pts[i], axis=1))
    return np.vstack([np.zeros((1, 3)), pts[chosen]])


def check_size(size: np.ndarray, name: str) -> None:
    """Refuse an object whose sides ``size`` (m, 3) leave :data:`LONGEST_SIDE_RANGE` /
    :data:`MIN_SHORTEST_SIDE`; the message gives the bounds."""
    lo, hi = LONGEST_SIDE_RANGE
    size = np.asarray(size, float)
    if not (lo <= size.max() <= hi) or size.min() < MIN_SHORTEST_SIDE:
        dims = " × ".join(f"{1000 * x:.5g}" for x in size)
        raise MeshImportError(
            f"{name}: {dims} mm is outside the objects karl handles: the longest side must be "
            f"{1000 * lo:.0f}-{1000 * hi:.0f} mm and the shortest at least {1000 * MIN_SHORTEST_SIDE:.0f} mm "
            "(check --units/--scale)"
        )


def check_mass(mass: float, name: str, how: str = "") -> None:
    """Refuse a mass (kg) outside :data:`MASS_RANGE`; ``how`` follows the value (e.g. volume and density)."""
    lo, hi = MASS_RANGE
    if not (np.isfinite(mass) and lo <= mass <= hi):
        raise MeshImportError(
            f"{name}: mass {mass:.4g} kg{how} is outside {lo * 1000:.0f} g - {hi:.1f} kg, the objects the 2F-85 "
            "grasps in karl's task (pass --mass or --density)"
        )


def import_mesh(
    path: str | Path,
    *,
    units: str | None = None,
    scale: float | None = None,
    up: str = "z",
    mass: float | None = None,
    density: float | None = None,
    max_parts: int = 16,
    seed: int = 0,
) -> ImportedMesh:
    """Load, scale, repair and decompose a mesh file (see the module docstring for the steps).

    Args:
        path: OBJ, STL, PLY, GLB/GLTF or OFF file.
        units: file units (``mm``, ``cm``, ``m``); alternatively ``scale`` (metres per file unit).
        up: the file axis that points up when the object stands upright (``z``, ``y``, ``-y`` …).
        mass: object mass (kg); else ``density`` (kg/m³, default :data:`DEFAULT_DENSITY`) × volume.
        max_parts: convex part budget for CoACD.
        seed: seed of CoACD and keypoint sampling.
    Raises:
        MeshImportError: with a one-line reason for every refused input.
    """
    path = Path(path)
    s = resolve_scale(units, scale)
    if mass is not None:
        check_mass(mass, path.name)  # before any work
    raw = load_mesh(path)
    ext = raw.bounds[1] - raw.bounds[0]
    if s is None:
        if ext.max() > MAX_METRES_EXTENT:
            raise MeshImportError(
                f"{path.name}: extent {ext.max():.4g} units would be {ext.max():.3g} m; that looks like "
                "millimetres (or centimetres): pass --units mm|cm or --scale"
            )
        s = 1.0
    raw.apply_scale(s)
    mesh, report = repair_mesh(raw, path.name)
    R = _up_rotation(up)
    T = np.eye(4)
    T[:3, :3] = R
    mesh.apply_transform(T)
    lo, hi = mesh.bounds
    extent = (hi - lo) / 2
    if np.any(2 * extent < MIN_EXTENT):
        raise MeshImportError(
            f"{path.name}: degenerate mesh: flat along an axis (size {np.round(2 * extent * 1000, 3).tolist()} mm)"
        )
    try:
        hull_vol = float(_hull(mesh).volume)
    except Exception:  # noqa: BLE001 - qhull fails on flat input
        hull_vol = 0.0
    if hull_vol < (MIN_EXTENT**3):
        raise MeshImportError(f"{path.name}: degenerate mesh: it encloses no volume")
    check_size(2 * extent, path.name)  # before the convex decomposition
    centre = (lo + hi) / 2
    mesh.apply_translation(-centre)
    T_src_obj = np.eye(4)
    T_src_obj[:3, :3] = R.T
    T_src_obj[:3, 3] = R.T @ centre
    parts, method = convex_decomposition(mesh, max_parts=max_parts, seed=seed)
    props = mass_properties(mesh, parts, mass=mass, density=density)
    keypoints = surface_keypoints(mesh, seed=seed)
    return ImportedMesh(
        visual=mesh, parts=parts, mass=props, keypoints=keypoints, scale=s, extent=extent,
        decomposition=method, repair=report, T_src_obj=T_src_obj,
    )
