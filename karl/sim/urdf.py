"""A small URDF reader that adds a robot's kinematic tree to an ``mujoco.MjSpec``.

MuJoCo's own URDF import drops visual meshes and offers no control over geom
classes; karl builds its scenes in code instead (Menagerie-style: visual geoms in
group 2 without contacts, collision geoms in group 3), so it reads the URDF itself.

Supported: ``revolute``/``continuous``/``prismatic``/``fixed`` joints, ``origin``
(xyz, rpy), ``axis``, ``limit``, ``inertial``, ``visual``/``collision`` with ``mesh``
(filename + scale), ``box``, ``cylinder``, ``sphere``.  ``mimic`` tags are returned so
the caller can turn them into MuJoCo joint equalities.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from karl.errors import KarlError
from karl.geometry import rpy_to_quat

#: Geom groups (MuJoCo convention used by Menagerie).
VISUAL_GROUP = 2
COLLISION_GROUP = 3


@dataclass
class UrdfGeom:
    kind: str  # "mesh" | "box" | "cylinder" | "sphere"
    pos: np.ndarray
    quat: np.ndarray
    mesh_file: Path | None = None
    mesh_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    size: tuple[float, ...] = ()


@dataclass
class UrdfLink:
    name: str
    visuals: list[UrdfGeom] = field(default_factory=list)
    collisions: list[UrdfGeom] = field(default_factory=list)
    mass: float = 0.0
    com: np.ndarray = field(default_factory=lambda: np.zeros(3))
    inertia: np.ndarray = field(default_factory=lambda: np.zeros(6))  # ixx iyy izz ixy ixz iyz


@dataclass
class UrdfJoint:
    name: str
    kind: str
    parent: str
    child: str
    pos: np.ndarray
    quat: np.ndarray
    axis: np.ndarray
    lower: float = 0.0
    upper: float = 0.0
    velocity: float = 0.0
    effort: float = 0.0
    mimic: tuple[str, float, float] | None = None  # (joint, multiplier, offset)


@dataclass
class Urdf:
    path: Path
    links: dict[str, UrdfLink]
    joints: dict[str, UrdfJoint]

    @property
    def root(self) -> str:
        children = {j.child for j in self.joints.values()}
        roots = [n for n in self.links if n not in children]
        if len(roots) != 1:
            raise KarlError(f"{self.path}: expected one root link, found {roots}")
        return roots[0]

    def children_of(self, link: str) -> list[UrdfJoint]:
        return [j for j in self.joints.values() if j.parent == link]


def _floats(text: str | None, default: tuple[float, ...]) -> np.ndarray:
    if text is None:
        return np.array(default, dtype=float)
    return np.array([float(v) for v in text.split()], dtype=float)


def _origin(el: ET.Element | None) -> tuple[np.ndarray, np.ndarray]:
    if el is None:
        return np.zeros(3), np.array([1.0, 0, 0, 0])
    xyz = _floats(el.get("xyz"), (0, 0, 0))
    rpy = _floats(el.get("rpy"), (0, 0, 0))
    return xyz, rpy_to_quat(rpy)


def _geom(el: ET.Element, base: Path) -> UrdfGeom | None:
    pos, quat = _origin(el.find("origin"))
    g = el.find("geometry")
    if g is None or len(g) == 0:
        return None
    shape = g[0]
    if shape.tag == "mesh":
        fname = shape.get("filename", "")
        if fname.startswith("package://"):
            fname = fname.split("/", 3)[-1]
        scale = tuple(_floats(shape.get("scale"), (1, 1, 1)))
        return UrdfGeom("mesh", pos, quat, mesh_file=(base / fname).resolve(), mesh_scale=scale)  # type: ignore[arg-type]
    if shape.tag == "box":
        return UrdfGeom("box", pos, quat, size=tuple(_floats(shape.get("size"), (0, 0, 0)) / 2))
    if shape.tag == "cylinder":
        return UrdfGeom("cylinder", pos, quat, size=(float(shape.get("radius")), float(shape.get("length")) / 2))
    if shape.tag == "sphere":
        return UrdfGeom("sphere", pos, quat, size=(float(shape.get("radius")),))
    return None


def read_urdf(path: str | Path) -> Urdf:
    """Parse a URDF file (mesh paths resolved relative to the file)."""
    path = Path(path)
    try:
        text = path.read_text()
        # Some URDFs use undeclared namespace prefixes on attributes (e.g. ``drake:acceleration``).
        text = re.sub(r"\s(\w+):(\w+)=", r" \1_\2=", text)
        text = re.sub(r"<(/?)(\w+):(\w+)", r"<\1\2_\3", text)
        root = ET.fromstring(text)
    except (OSError, ET.ParseError) as e:
        raise KarlError(f"cannot read URDF {path}: {e}") from None
    base = path.parent
    links: dict[str, UrdfLink] = {}
    for le in root.findall("link"):
        link = UrdfLink(le.get("name", ""))
        for ve in le.findall("visual"):
            if (g := _geom(ve, base)) is not None:
                link.visuals.append(g)
        for ce in le.findall("collision"):
            if (g := _geom(ce, base)) is not None:
                link.collisions.append(g)
        ie = le.find("inertial")
        if ie is not None:
            m = ie.find("mass")
            link.mass = float(m.get("value", 0)) if m is not None else 0.0
            link.com, _ = _origin(ie.find("origin"))
            inn = ie.find("inertia")
            if inn is not None:
                link.inertia = np.array(
                    [float(inn.get(k, 0)) for k in ("ixx", "iyy", "izz", "ixy", "ixz", "iyz")]
                )
        links[link.name] = link
    joints: dict[str, UrdfJoint] = {}
    for je in root.findall("joint"):
        pos, quat = _origin(je.find("origin"))
        lim = je.find("limit")
        mim = je.find("mimic")
        parent = je.find("parent")
        child = je.find("child")
        if parent is None or child is None:
            raise KarlError(f"{path}: joint {je.get('name')} lacks parent/child")
        j = UrdfJoint(
            name=je.get("name", ""),
            kind=je.get("type", "fixed"),
            parent=parent.get("link", ""),
            child=child.get("link", ""),
            pos=pos,
            quat=quat,
            axis=_floats(je.find("axis").get("xyz") if je.find("axis") is not None else None, (1, 0, 0)),
            lower=float(lim.get("lower", 0)) if lim is not None else 0.0,
            upper=float(lim.get("upper", 0)) if lim is not None else 0.0,
            velocity=float(lim.get("velocity", 0)) if lim is not None else 0.0,
            effort=float(lim.get("effort", 0)) if lim is not None else 0.0,
            mimic=(
                (mim.get("joint", ""), float(mim.get("multiplier", 1)), float(mim.get("offset", 0)))
                if mim is not None
                else None
            ),
        )
        joints[j.name] = j
    return Urdf(path, links, joints)


def add_geom(
    spec: mujoco.MjSpec,
    body: mujoco.MjsBody,
    g: UrdfGeom,
    *,
    name: str,
    visual: bool,
    rgba: tuple[float, float, float, float],
    mesh_prefix: str,
    contype: int = 0,
    conaffinity: int = 0,
) -> mujoco.MjsGeom:
    """Add one URDF geom to ``body``; visual geoms never collide."""
    geom = body.add_geom()
    geom.name = name
    geom.pos = g.pos
    geom.quat = g.quat
    geom.rgba = rgba
    geom.group = VISUAL_GROUP if visual else COLLISION_GROUP
    geom.contype = 0 if visual else contype
    geom.conaffinity = 0 if visual else conaffinity
    if visual:
        geom.density = 0.0
        geom.mass = 0.0
    if g.kind == "mesh":
        assert g.mesh_file is not None
        mname = f"{mesh_prefix}{g.mesh_file.parent.name}_{g.mesh_file.stem}_{'x'.join(f'{s:g}' for s in g.mesh_scale)}"
        if spec.mesh(mname) is None:
            mesh = spec.add_mesh()
            mesh.name = mname
            mesh.file = str(g.mesh_file)
            mesh.scale = g.mesh_scale
        geom.type = mujoco.mjtGeom.mjGEOM_MESH
        geom.meshname = mname
    else:
        set_primitive(geom, g.kind, g.size)
    return geom


_PRIMITIVE_TYPES = {
    "box": mujoco.mjtGeom.mjGEOM_BOX,
    "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
    "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
}


def set_primitive(geom: mujoco.MjsGeom, kind: str, size: tuple[float, ...]) -> None:
    """Make ``geom`` a box (half extents), cylinder (radius, half length) or sphere (radius), m."""
    if kind not in _PRIMITIVE_TYPES:
        raise KarlError(f"unknown primitive geom kind {kind!r}; allowed: {', '.join(_PRIMITIVE_TYPES)}")
    geom.type = _PRIMITIVE_TYPES[kind]
    geom.size = (*size, *([0.0] * (3 - len(size))))
