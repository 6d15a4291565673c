"""Procedural objects: a seeded distribution of simple shapes to train and evaluate over.

:func:`generate_shape` turns ``(family, seed, draw)`` into one closed, convex triangle mesh
(metres, object frame: origin at the bounding-box centre, z up when the object rests on its
base) with a density-based mass, a symmetry code and a colour.  The same arguments always
give the same shape (NumPy ``default_rng`` seeded from the family index, the seed and the
draw; no global state).

Families and their ranges (full sizes in mm; ``U`` uniform, ``logU`` log-uniform):

=========  ==========================================================  ========  =======================
family     size (mm)                                                   symmetry  rests on
=========  ==========================================================  ========  =======================
box        grasp side U(25, 68), other side U(25, 160) (x/y at random),  none      a face
           height U(30, min(220, 4 × narrower side))
cylinder   Ø U(24, 68), height U(30, min(220, 4 × Ø)), 32 sections       z         its flat end
sphere     Ø U(30, 68), icosphere (162 vertices)                         full      a point (rolls)
capsule    Ø U(42, 64), length U(Ø + 20, min(220, Ø + 160)), lying     none      its side (rolls about x)
           along x (an upright capsule would balance on a point)
blob       convex hull of a 42-vertex icosphere scaled to semi-axes (mm)   none      a flat base
           (grasp axis U(12, 30), other U(15, 50), z U(15, 60)) with
           radial noise U(0.85, 1.15) per vertex; bottom cut flat at
           U(50, 80) % of the lower semi-axis
=========  ==========================================================  ========  =======================

Every shape satisfies the envelope checked by :func:`check_envelope`: smallest size ≥
:data:`MIN_WIDTH` (20 mm), longest ≤ :data:`MAX_EXTENT` (250 mm, inside the wrist camera's
view and the gripper's reach around it), and a horizontal size ≤ :data:`GRASP_WIDTH` (70 mm),
so the 2F-85's 85 mm stroke closes on it with ≥ 15 mm to spare.  A blob that misses the
envelope is redrawn from the same random stream.

Mass = density × volume with density logU(200, 1200) kg/m³ (foam and hollow plastic up to
water-filled), clipped to [:data:`MIN_MASS`, :data:`MAX_MASS`] = [0.03, 1.0] kg.

Two fixed sets ship as built-in objects in ``assets/objects/`` (:data:`TRAIN_SET`, 12 objects
named ``proc <family> <k>``; :data:`HELDOUT_SET`, 6 objects named ``heldout <family> <k>``,
seeds disjoint from training).  :func:`build_procedural` writes them through the same import
pipeline as a user mesh (:func:`karl.objects.registry.register_object`) and builds each
physics-verified grasp pool; a draw whose pool holds fewer than :data:`MIN_HELD` grasps is
rejected (logged) and redrawn with ``draw + 1``.  ``meta.toml`` records the generator's
set, family, seed, draw and parameters.  Regenerate with::

    python -m karl.objects.procedural --out assets/objects
"""

from __future__ import annotations

import argparse
import colorsys
import logging
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

log = logging.getLogger(__name__)

#: Version of the generator; bump when a family's sampling changes (the shapes change with it).
GENERATOR_VERSION = 1
FAMILIES = ("box", "cylinder", "sphere", "capsule", "blob")
#: Smallest size (m) of any shape along any axis.
MIN_WIDTH = 0.020
#: Largest size (m) of any shape along any axis.
MAX_EXTENT = 0.250
#: Some horizontal size (m) must be at most this: the 2F-85 (85 mm stroke) closes on it with margin.
GRASP_WIDTH = 0.070
#: Mass range (kg) after density × volume.
MIN_MASS, MAX_MASS = 0.03, 1.0
#: Density range (kg/m³), sampled log-uniformly.
DENSITY_RANGE = (200.0, 1200.0)
#: Fewest held grasps a shipped object's pool must have; fewer rejects the draw.
MIN_HELD = 20
#: Redraws tried per object before giving up.
MAX_DRAWS = 5
#: Tallest size (m) of boxes, cylinders and capsules.
_MAX_HEIGHT = 0.220


@dataclass(frozen=True)
class GeneratedShape:
    """One generated object (units m, kg, kg/m³; mesh in the object frame, bbox centre at the origin).

    Attributes:
        family: one of :data:`FAMILIES`.
        seed / draw: the generator inputs.
        mesh: closed convex triangle mesh.
        params: the family's dimensions (m) and shape parameters, as recorded in ``meta.toml``.
        density: sampled density (kg/m³).
        mass: density × volume clipped to [MIN_MASS, MAX_MASS] (kg).
        symmetric: ``"none"``, ``"z"`` or ``"full"`` (see :class:`karl.objects.ObjectSpec`).
        rgba: display colour.
    """

    family: str
    seed: int
    draw: int
    mesh: trimesh.Trimesh
    params: dict[str, float | list[float]]
    density: float
    mass: float
    symmetric: str
    rgba: tuple[float, float, float, float]

    @property
    def size(self) -> np.ndarray:
        """Full bounding-box size (3,) (m)."""
        return self.mesh.bounds[1] - self.mesh.bounds[0]


@dataclass(frozen=True)
class ProceduralObject:
    """One member of a shipped set: its registry name and generator inputs."""

    name: str
    family: str
    seed: int
    object_set: str  # "train" | "heldout"
    aliases: tuple[str, ...] = field(default=())


# ------------------------------------------------------------------ families


def _box(rng: np.random.Generator) -> tuple[trimesh.Trimesh, dict, str]:
    a = rng.uniform(0.025, 0.068)  # the side the pads close across
    b = rng.uniform(0.025, 0.160)
    h = rng.uniform(0.030, min(_MAX_HEIGHT, 4.0 * min(a, b)))
    sx, sy = (a, b) if rng.random() < 0.5 else (b, a)
    mesh = trimesh.creation.box(extents=(sx, sy, h))
    return mesh, {"size": [sx, sy, h]}, "none"


def _cylinder(rng: np.random.Generator) -> tuple[trimesh.Trimesh, dict, str]:
    r = rng.uniform(0.012, 0.034)
    h = rng.uniform(0.030, min(_MAX_HEIGHT, 8.0 * r))
    mesh = trimesh.creation.cylinder(radius=r, height=h, sections=32)
    return mesh, {"radius": r, "height": h}, "z"


def _sphere(rng: np.random.Generator) -> tuple[trimesh.Trimesh, dict, str]:
    r = rng.uniform(0.015, 0.034)
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=r)
    return mesh, {"radius": r}, "full"


def _capsule(rng: np.random.Generator) -> tuple[trimesh.Trimesh, dict, str]:
    r = rng.uniform(0.021, 0.032)  # thinner lying capsules leave the pads no room above the table
    length = rng.uniform(2 * r + 0.020, min(_MAX_HEIGHT, 2 * r + 0.160))  # tip to tip
    mesh = trimesh.creation.capsule(height=length - 2 * r, radius=r, count=[16, 8])
    mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0.0, 1.0, 0.0]))  # axis z -> x
    return mesh, {"radius": r, "length": length}, "none"


def _blob(rng: np.random.Generator) -> tuple[trimesh.Trimesh, dict, str]:
    grasp_axis = rng.uniform(0.012, 0.030)  # semi-axes (m)
    other = rng.uniform(0.015, 0.050)
    semi = np.array([grasp_axis, other] if rng.random() < 0.5 else [other, grasp_axis])
    semi = np.append(semi, rng.uniform(0.015, 0.060))
    ico = trimesh.creation.icosphere(subdivisions=1)
    v = ico.vertices / np.linalg.norm(ico.vertices, axis=1, keepdims=True)
    noise = rng.uniform(0.85, 1.15, size=len(v))
    v = v * semi * noise[:, None]
    flat = rng.uniform(0.5, 0.8)
    v[:, 2] = np.maximum(v[:, 2], -flat * semi[2])  # flat base: the blob stands upright
    mesh = trimesh.convex.convex_hull(v)
    return mesh, {"semi_axes": [float(x) for x in semi], "noise": [0.85, 1.15], "base_cut": flat}, "none"


_FAMILY_MAKERS: dict[str, Callable[[np.random.Generator], tuple[trimesh.Trimesh, dict, str]]] = {
    "box": _box, "cylinder": _cylinder, "sphere": _sphere, "capsule": _capsule, "blob": _blob,
}


def check_envelope(size: np.ndarray) -> str | None:
    """Why a shape of full size ``size`` (3,) (m) misses the envelope, or ``None`` when it fits."""
    size = np.asarray(size, float)
    if size.min() < MIN_WIDTH - 1e-9:
        return f"thinnest size {1000 * size.min():.1f} mm < {1000 * MIN_WIDTH:.0f} mm"
    if size.max() > MAX_EXTENT + 1e-9:
        return f"longest size {1000 * size.max():.1f} mm > {1000 * MAX_EXTENT:.0f} mm"
    if size[:2].min() > GRASP_WIDTH + 1e-9:
        return f"narrower horizontal size {1000 * size[:2].min():.1f} mm > {1000 * GRASP_WIDTH:.0f} mm"
    return None


def _colour(rng: np.random.Generator) -> tuple[float, float, float, float]:
    r, g, b = colorsys.hsv_to_rgb(rng.random(), rng.uniform(0.45, 0.85), rng.uniform(0.55, 0.95))
    return (round(r, 3), round(g, 3), round(b, 3), 1.0)


def generate_shape(family: str, seed: int, draw: int = 0) -> GeneratedShape:
    """The shape of ``family`` for ``seed`` (and redraw number ``draw``); deterministic.

    Raises:
        UnknownNameError: unknown family.
    """
    from karl.errors import UnknownNameError

    if family not in _FAMILY_MAKERS:
        raise UnknownNameError("procedural object family", family, FAMILIES)
    rng = np.random.default_rng([GENERATOR_VERSION, FAMILIES.index(family), int(seed), int(draw)])
    for _ in range(100):
        mesh, params, symmetric = _FAMILY_MAKERS[family](rng)
        mesh.apply_translation(-(mesh.bounds[0] + mesh.bounds[1]) / 2)
        if check_envelope(mesh.bounds[1] - mesh.bounds[0]) is None:
            break
    else:  # pragma: no cover - the ranges make this practically impossible
        raise RuntimeError(f"{family} seed {seed}: no shape inside the envelope after 100 tries")
    lo, hi = np.log(DENSITY_RANGE[0]), np.log(DENSITY_RANGE[1])
    density = float(np.exp(rng.uniform(lo, hi)))
    mass = float(np.clip(density * mesh.volume, MIN_MASS, MAX_MASS))
    params = {k: ([float(x) for x in v] if isinstance(v, list) else float(v)) for k, v in params.items()}
    return GeneratedShape(family, int(seed), int(draw), mesh, params, density, mass, symmetric, _colour(rng))


# ------------------------------------------------------------------ the shipped sets


def _make_set(
    families: tuple[str, ...], prefix: str, first_seed: int, object_set: str
) -> tuple[ProceduralObject, ...]:
    """Objects named ``<prefix> <family> <k>`` (k counts per family) with seeds ``first_seed + i``."""
    count: dict[str, int] = {}
    out = []
    for i, fam in enumerate(families):
        k = count.get(fam, 0)
        count[fam] = k + 1
        out.append(ProceduralObject(f"{prefix} {fam} {k}", fam, first_seed + i, object_set))
    return tuple(out)


#: The procedural training set: 12 objects, seeds 100–111.
TRAIN_SET = _make_set(
    ("box", "cylinder", "sphere", "capsule", "blob", "box",
     "cylinder", "capsule", "blob", "box", "sphere", "blob"),
    "proc", 100, "train",
)
#: The held-out set: 6 objects of the same families, seeds 900–905 (never used in training).
HELDOUT_SET = _make_set(("box", "cylinder", "sphere", "capsule", "blob", "blob"), "heldout", 900, "heldout")
PROCEDURAL_OBJECTS = TRAIN_SET + HELDOUT_SET


def build_procedural(
    out_dir: Path | None = None,
    *,
    names: tuple[str, ...] | None = None,
    n_grasps: int = 200,
    min_held: int = MIN_HELD,
    max_draws: int = MAX_DRAWS,
    progress: Callable[[str, int, int], None] | None = None,
) -> list[Path]:
    """(Re)generate the shipped procedural objects: mesh, collision part, metadata, verified grasp pool.

    Each object goes through :func:`karl.objects.registry.register_object` like a user mesh; its
    pool is sampled and physics-verified with :func:`karl.grasping.build_grasp_pool` (seed = the
    object's seed).  A draw with fewer than ``min_held`` held grasps is rejected with a log line
    and redrawn (``draw + 1``), up to ``max_draws`` draws.

    Args:
        out_dir: target folder (default ``assets/objects`` of the repository).
        names: subset of :data:`PROCEDURAL_OBJECTS` names (default all).
        n_grasps: grasp candidates sampled and verified per object.
        min_held: fewest held grasps accepted.
        max_draws: draws tried per object.
        progress: optional ``(stage, done, total)`` callback of the pool builder.
    Returns:
        The object folders written.
    Raises:
        GraspPoolError: an object kept failing after ``max_draws`` draws (its folder is removed).
    """
    # Generating assets needs the grasp pool builder, which sits above objects/ in the layers;
    # the import stays inside this build-time function (the registry itself never imports it).
    from karl.grasping.pool import GraspPoolError, build_grasp_pool
    from karl.objects.registry import BUILTIN_DIR, register_object

    out_dir = Path(out_dir) if out_dir is not None else BUILTIN_DIR
    out_dir.mkdir(parents=True, exist_ok=True)
    unknown = set(names or ()) - {r.name for r in PROCEDURAL_OBJECTS}
    if unknown:
        from karl.errors import UnknownNameError

        raise UnknownNameError("procedural object", sorted(unknown)[0], [r.name for r in PROCEDURAL_OBJECTS])
    written = []
    for recipe in PROCEDURAL_OBJECTS:
        if names is not None and recipe.name not in names:
            continue
        for draw in range(max_draws):
            shape = generate_shape(recipe.family, recipe.seed, draw)
            generator = {
                "module": "karl.objects.procedural", "version": GENERATOR_VERSION, "set": recipe.object_set,
                "family": recipe.family, "seed": recipe.seed, "draw": draw, **shape.params,
                "density": shape.density, "n_grasps": n_grasps, "grasp_seed": recipe.seed, "min_held": min_held,
            }
            with tempfile.TemporaryDirectory() as tmp:
                src = Path(tmp) / f"{recipe.name.replace(' ', '_')}.obj"
                shape.mesh.export(src)
                entry = register_object(
                    src, name=recipe.name, aliases=recipe.aliases, mass=shape.mass, units="m", registry=out_dir,
                    force=True, symmetric=shape.symmetric, rgba=shape.rgba, seed=recipe.seed,
                    check_conflicts=False, generator=generator,
                )
            try:
                pool = build_grasp_pool(entry, n=n_grasps, seed=recipe.seed, progress=progress)
                n_held, n_cand = pool.n_held, len(pool)
            except GraspPoolError:  # not one collision-free candidate
                n_held, n_cand = 0, 0
            if n_held >= min_held:
                break
            log.warning(
                "rejecting %r draw %d (%s, seed %d): only %d of %d grasps held (need %d); redrawing",
                recipe.name, draw, recipe.family, recipe.seed, n_held, n_cand, min_held,
            )
        else:
            shutil.rmtree(entry.folder, ignore_errors=True)
            raise GraspPoolError(
                f"{recipe.name}: no draw of {max_draws} gave {min_held} held grasps; widen the family's ranges"
            )
        log.info(
            "procedural object %r (%s, seed %d, draw %d): size %s mm, %.3f kg, %d of %d grasps held -> %s",
            recipe.name, recipe.family, recipe.seed, draw, np.round(1000 * shape.size).astype(int).tolist(),
            shape.mass, pool.n_held, len(pool), entry.folder,
        )
        written.append(entry.folder)
    return written


def main(argv: list[str] | None = None) -> None:
    """``python -m karl.objects.procedural [--out DIR] [--name NAME ...] [--n N]``."""
    parser = argparse.ArgumentParser(description="Generate karl's procedural training and held-out objects.")
    parser.add_argument("--out", type=Path, default=None, help="target folder (default assets/objects)")
    parser.add_argument("--name", action="append", default=None, help="only this object (repeatable)")
    parser.add_argument("--n", type=int, default=200, help="grasp candidates per object")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    for folder in build_procedural(args.out, names=tuple(args.name) if args.name else None, n_grasps=args.n):
        print(folder)


if __name__ == "__main__":
    main()
