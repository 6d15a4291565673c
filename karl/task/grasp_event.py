"""The grasp as an event that takes time: per-env phases and the two judges.

Phases of one env's gripper (``GraspEvent.phase``), each a number of control steps::

    OPEN ──close──> CLOSING ──judge passes──> SETTLE ──> LIFT ──> HOLD ──judge passes──> success
                      │ fails                                         │ fails
                      v                                               v
                   REOPENING ──────────────> OPEN  <──────────────────┘

* CLOSING lasts the 2F-85's closing time (``stroke / speed`` of ``robot.toml [gripper]``); the
  policy keeps acting and the object keeps moving.
* SETTLE (``settle_time``, the stabilisation pause before lifting, KARL §IV-C), LIFT
  (``lift_height`` straight up at the motion-limit profile's TCP speed) and HOLD (``hold_time``)
  are scripted: the policy's arm action is ignored.
* REOPENING takes the same time as closing; the policy acts meanwhile, retries are not capped
  (unless ``max_grasp_attempts`` says so, a training option).

Judges (``EnvConfig.judge``):

* ``kinematic`` (training): :class:`KinematicJudge`, a cheap stand-in for the physics judge.  Its
  default rule (``close_rule = "contact"``) replays the pads closing on the *true* object pose and
  the object's own surface: the open fingers must not start inside the object, both pads must
  reach it before CLOSING ends, and there both contact patches must face their pad and be wide
  enough; the first milestone's rule (``"keypoints"``: every closing step within ``close_distance``
  of the grasp keypoints and slower than ``close_max_rel_speed``) is kept as an option.  The lift
  and hold are then time the episode spends without steps: time to grasp = end of closing +
  settle + lift + hold (see :func:`kinematic_lift_time`).
* ``physics`` (evaluation): :class:`PhysicsJudge` runs each closure in MuJoCo physics inside the
  episode (:mod:`karl.sim.grasp_physics`): the arm moves as commanded, the object is carried by its
  scripted motion until both pads touch it, then it is under contact forces and gravity; SETTLE,
  LIFT and HOLD are stepped for real and the hold test decides.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from karl.geometry.jit import njit, njit_helper
from karl.geometry.transforms import invert

PHASE_OPEN = 0
PHASE_CLOSING = 1
PHASE_SETTLE = 2
PHASE_LIFT = 3
PHASE_HOLD = 4
PHASE_REOPENING = 5
PHASE_NAMES = ("open", "closing", "settle", "lift", "hold", "reopening")
#: Phases in which the scripted lift, not the policy, commands the arm.
SCRIPTED_PHASES = (PHASE_SETTLE, PHASE_LIFT, PHASE_HOLD)


def kinematic_lift_time(settle_time: float, lift_height: float, tcp_speed: float, hold_time: float) -> float:
    """Seconds the kinematic judge adds after a passed closure: settle + lift + hold.

    The lift runs at the profile's TCP speed with a 0.2 s allowance for accelerating and the final
    approach to the height (the physics lift's P-controller slows down over the last centimetres).
    """
    return settle_time + lift_height / tcp_speed + 0.2 + hold_time


#: Rules of the kinematic judge (``EnvConfig.close_rule``).
CLOSE_RULES = ("contact", "keypoints")
#: Spacing (m) of the object surface samples the contact rule tests the pads against.
CONTACT_SPACING = 0.003
#: Depth (m) of a pad's contact patch: the object's samples within this of its outermost point on that side.
PATCH_DEPTH = 0.003
#: Edge (m) of the cubes the contact rule buckets surface samples in: a pad's sweep (22 × 37.5 mm) rules
#: out whole cubes before their samples are looked at.
CONTACT_CELL = 0.01


def contact_cells(points: np.ndarray, cell: float = CONTACT_CELL):
    """``(cell_start (C + 1,), cell_center (C, 3), cell_radius (C,), cell_points (M,))`` of samples
    ``points`` (M, 3) bucketed in cubes of edge ``cell`` (m): cell ``c`` lists its samples' indices in
    ascending order; its centre is their mean and its radius their largest distance from it."""
    key = np.floor(points / cell).astype(np.int64)
    key -= key.min(axis=0)
    dims = key.max(axis=0) + 1
    flat = (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
    order = np.argsort(flat, kind="stable")  # stable: ascending sample index inside a cell
    _, first = np.unique(flat[order], return_index=True)
    start = np.append(first, len(points)).astype(np.int64)
    center = np.empty((len(first), 3))
    radius = np.empty(len(first))
    for c in range(len(first)):
        pts = points[order[start[c] : start[c + 1]]]
        center[c] = pts.mean(axis=0)
        radius[c] = np.sqrt(((pts - center[c]) ** 2).sum(axis=1).max())
    return start, center, radius, order.astype(np.int64)


@dataclass(frozen=True)
class ContactModel:
    """An object as the contact rule sees it (object frame, m): surface samples with outward normals
    (faces buried inside another collision part dropped) and the half-spaces of its convex collision
    parts (``plane_n · x ≤ plane_b`` inside; part ``k`` owns rows ``part_start[k] : part_start[k + 1]``)."""

    points: np.ndarray
    normals: np.ndarray
    plane_n: np.ndarray
    plane_b: np.ndarray
    part_start: np.ndarray
    #: Each convex part's bounding sphere (centre (P, 3), radius (P,)): a point outside it is outside the part.
    part_center: np.ndarray
    part_radius: np.ndarray
    #: The samples bucketed in cubes of :data:`CONTACT_CELL` (:func:`contact_cells`): cell ``c`` holds
    #: samples ``cell_points[cell_start[c] : cell_start[c + 1]]`` (ascending), all within
    #: ``cell_radius[c]`` of ``cell_center[c]``.
    cell_start: np.ndarray
    cell_center: np.ndarray
    cell_radius: np.ndarray
    cell_points: np.ndarray


@dataclass(frozen=True)
class PadGeometry:
    """The 2F-85's pads in the TCP frame (m): x = closing axis, z = approach.

    ``opening(t)`` = stroke − speed·t between the pads' inner faces; each pad's centre moves along its
    chord from ``z_open`` (open) to ``z_closed`` (closed); ``finger_samples`` are points of both fingers
    (pad and finger back) at the physics model's open stop (the stroke), for the penetration test.
    """

    stroke: float
    speed: float
    max_opening: float
    min_opening: float
    z_open: float
    z_closed: float
    half_y: float
    half_z: float
    hold_min_opening: float
    finger_samples: np.ndarray


_MODELS: dict[tuple[str, float], ContactModel] = {}
_PADS: list[PadGeometry] = []


def _part_meshes(obj):
    import trimesh

    from karl.geometry import quat_to_mat

    out = []
    for p in obj.parts:
        if p.visual_only:
            continue
        if p.kind == "mesh":
            m = trimesh.load(p.mesh_file, force="mesh")
        elif p.kind == "box":
            m = trimesh.creation.box(extents=2.0 * np.asarray(p.size, float))
        elif p.kind == "cylinder":
            m = trimesh.creation.cylinder(radius=p.size[0], height=2.0 * p.size[1], sections=48)
        elif p.kind == "sphere":
            m = trimesh.creation.icosphere(subdivisions=2, radius=p.size[0])
        elif p.kind == "capsule":
            m = trimesh.creation.capsule(radius=p.size[0], height=2.0 * p.size[1])
        else:  # pragma: no cover - GeomPart documents these kinds only
            raise ValueError(f"unknown part kind {p.kind!r}")
        T = np.eye(4)
        T[:3, :3] = quat_to_mat(np.asarray(p.quat, float))
        T[:3, 3] = p.pos
        m = m.copy()
        m.apply_transform(T)
        out.append(m)
    return out


def contact_model(obj, spacing: float = CONTACT_SPACING) -> ContactModel:
    """:class:`ContactModel` of an :class:`~karl.objects.spec.ObjectSpec` (built once per object name;
    evenly spaced samples, seed 0: the same on every machine)."""
    import logging

    import trimesh

    key = (obj.name, float(spacing))
    if key in _MODELS:
        return _MODELS[key]
    meshes = _part_meshes(obj)
    ns, bs, start, centers, radii = [], [], [0], [], []
    for m in meshes:
        h = m.convex_hull
        n = np.asarray(h.face_normals, float)
        ns.append(n)
        bs.append(np.einsum("ij,ij->i", n, h.vertices[h.faces[:, 0]]))
        start.append(start[-1] + len(n))
        V = np.asarray(h.vertices, float)
        c = 0.5 * (V.min(axis=0) + V.max(axis=0))
        centers.append(c)
        radii.append(float(np.linalg.norm(V - c, axis=1).max()) * (1.0 + 1e-9) + 1e-12)  # rounding-safe
    plane_n, plane_b, part_start = np.concatenate(ns), np.concatenate(bs), np.asarray(start, np.int64)
    part_center, part_radius = np.ascontiguousarray(centers, float), np.asarray(radii, float)
    pts, nrm = [], []
    level = logging.getLogger("trimesh").level
    logging.getLogger("trimesh").setLevel(logging.ERROR)  # "only got k/n samples" is the spacing at work
    try:
        for m in meshes:
            count = max(50, int(m.area / spacing**2))
            x, f = trimesh.sample.sample_surface_even(m, count, radius=0.7 * spacing, seed=0)
            pts.append(np.asarray(x, float))
            nrm.append(np.asarray(m.face_normals[f], float))
    finally:
        logging.getLogger("trimesh").setLevel(level)
    P, N = np.concatenate(pts), np.concatenate(nrm)
    keep = _inside_depth(P, plane_n, plane_b, part_start, part_center, part_radius) < 1e-3  # not surface
    P, N = np.ascontiguousarray(P[keep]), np.ascontiguousarray(N[keep])
    model = ContactModel(P, N, plane_n, plane_b, part_start, part_center, part_radius, *contact_cells(P))
    _MODELS[key] = model
    return model


def pad_geometry() -> PadGeometry:
    """:class:`PadGeometry` of the built-in robot (``robot.toml [gripper]``, the URDF's pads)."""
    if _PADS:
        return _PADS[0]
    from karl.sim.config import load_robot_config
    from karl.sim.robot import gripper_geometry

    g = gripper_geometry()
    gc = load_robot_config().gripper
    tcp_z = float(g.tcp[2])
    hx, hy, hz = float(g.pad_half[1]), float(g.pad_half[0]), float(g.pad_half[2])  # pad box in the base frame
    z_open = float(g.pad_open[0, 2]) - tcp_z
    face = 0.5 * gc.stroke  # the physics model's open stop: inner faces at ± stroke / 2
    samples = []
    for side in (1.0, -1.0):
        # pad box (thickness 2 hx behind its face) and the finger back behind it (robot.py: 8 mm thick,
        # 60 mm long, its centre 20 mm behind the pad's along the approach)
        for x0, x1, z0, z1 in ((face, face + 2 * hx, z_open - hz, z_open + hz),
                               (face + 2 * hx + 0.001, face + 2 * hx + 0.009, z_open - 0.05, z_open + 0.01)):
            X, Y, Z = np.meshgrid(np.linspace(x0, x1, 3), np.linspace(-hy, hy, 3), np.linspace(z0, z1, 5),
                                  indexing="ij")
            samples.append(np.stack([side * X.ravel(), Y.ravel(), Z.ravel()], axis=1))
    pads = PadGeometry(
        stroke=float(gc.stroke), speed=float(gc.speed), max_opening=float(g.max_opening),
        min_opening=float(abs(g.pad_closed[0, 0] - g.pad_closed[1, 0]) - 2 * hx),
        z_open=z_open, z_closed=float(g.pad_closed[0, 2]) - tcp_z, half_y=hy, half_z=hz,
        hold_min_opening=float(gc.hold_min_opening), finger_samples=np.concatenate(samples),
    )
    _PADS.append(pads)
    return pads


def pad_opening(pads: PadGeometry, t_phys) -> np.ndarray:
    """m between the pads' inner faces ``t_phys`` s after the closure began (before they meet anything)."""
    return np.clip(pads.stroke - pads.speed * np.asarray(t_phys, float), pads.min_opening, pads.stroke)


def _pad_z(pads: PadGeometry, opening: np.ndarray) -> np.ndarray:
    f = (pads.max_opening - opening) / (pads.max_opening - pads.min_opening)
    return pads.z_open + (pads.z_closed - pads.z_open) * f


def _inside_depth(X, plane_n, plane_b, part_start, part_center, part_radius) -> np.ndarray:
    """Depth (m) of points ``X`` (k, 3) inside the object, clipped at 0:
    ``max(0, max_p min_{f ∈ p} (b_f − n_f · x))`` over the convex parts ``p`` (0 outside or on the surface)."""
    X = np.ascontiguousarray(X, float)
    part_start = np.asarray(part_start, np.int64)
    return _inside_depth_kernel(X, np.ascontiguousarray(plane_n, float), np.ascontiguousarray(plane_b, float),
                                part_start, np.ascontiguousarray(part_center, float), np.asarray(part_radius, float),
                                np.zeros(1, np.int64), np.array([len(part_start) - 1], np.int64), max(len(X), 1))


@njit_helper
def _point_depth(x0, x1, x2, plane_n, plane_b, part_start, part_c, part_r, lo, hi):
    """Depth (m, ≥ 0) of the point ``(x0, x1, x2)`` inside parts ``lo : hi``: the deepest part's
    ``min_f (b_f − n_f · x)``, 0 outside them all.  A part whose bounding sphere (``part_c``, ``part_r``)
    the point lies outside of is skipped: its depth there is negative."""
    best = 0.0  # only depths inside count: a face the point lies outside of ends that part at once
    for p in range(lo, hi):
        c0, c1, c2 = x0 - part_c[p, 0], x1 - part_c[p, 1], x2 - part_c[p, 2]
        if c0 * c0 + c1 * c1 + c2 * c2 > part_r[p] * part_r[p]:
            continue
        worst = np.inf
        for f in range(part_start[p], part_start[p + 1]):
            d = plane_b[f] - (plane_n[f, 0] * x0 + plane_n[f, 1] * x1 + plane_n[f, 2] * x2)
            if d < worst:
                worst = d
                if worst <= best:
                    break  # this part cannot beat the best one
        if worst > best:
            best = worst
    return best


@njit
def _inside_depth_kernel(X, plane_n, plane_b, part_start, part_c, part_r, part_lo, part_hi, per):
    """Point ``i`` is tested against parts ``part_lo[b] : part_hi[b]``, ``b = i // per`` (blocks of ``per``
    points, one object each)."""
    out = np.empty(X.shape[0])
    for i in range(X.shape[0]):
        b = i // per
        out[i] = _point_depth(X[i, 0], X[i, 1], X[i, 2], plane_n, plane_b, part_start, part_c, part_r, part_lo[b],
                              part_hi[b])
    return out


@njit
def _finger_depth_kernel(T, S, plane_n, plane_b, part_start, part_c, part_r, part_lo, part_hi):
    """(m,) deepest of the samples ``S`` (s, 3) (TCP frame) inside the object for poses ``T`` (m, 4, 4)
    (object frame); pose ``k`` is tested against parts ``part_lo[k] : part_hi[k]``."""
    out = np.empty(T.shape[0])
    for k in range(T.shape[0]):
        best = 0.0
        for s in range(S.shape[0]):
            s0, s1, s2 = S[s, 0], S[s, 1], S[s, 2]
            x0 = (T[k, 0, 0] * s0 + T[k, 0, 1] * s1 + T[k, 0, 2] * s2) + T[k, 0, 3]
            x1 = (T[k, 1, 0] * s0 + T[k, 1, 1] * s1 + T[k, 1, 2] * s2) + T[k, 1, 3]
            x2 = (T[k, 2, 0] * s0 + T[k, 2, 1] * s1 + T[k, 2, 2] * s2) + T[k, 2, 3]
            d = _point_depth(x0, x1, x2, plane_n, plane_b, part_start, part_c, part_r, part_lo[k], part_hi[k])
            if d > best:
                best = d
        out[k] = best
    return out


def finger_penetration(model: "ContactModel | ContactSet", T_obj_tcp: np.ndarray,
                       pads: PadGeometry | None = None, which: np.ndarray | None = None) -> np.ndarray:
    """(m,) deepest point of either open finger inside the object for TCP poses ``T_obj_tcp`` (m, 4, 4)
    in the object frame (0 when no finger touches it).  ``model`` may be a :class:`ContactSet`, with
    ``which`` (m,) each pose's object in it."""
    pads = pads or pad_geometry()
    cs = model if isinstance(model, ContactSet) else ContactSet.of([model])
    which = np.zeros(len(T_obj_tcp), np.int64) if which is None else np.asarray(which, np.int64)
    return _finger_depth_kernel(np.ascontiguousarray(T_obj_tcp, float), np.ascontiguousarray(pads.finger_samples, float),
                                cs.plane_n, cs.plane_b, cs.part_start, cs.part_center, cs.part_radius,
                                cs.parts_of[which], cs.parts_of[which + 1])


def pad_contacts(model: "ContactModel | ContactSet", T_obj_tcp: np.ndarray, opening: np.ndarray,
                 pads: PadGeometry | None = None, which: np.ndarray | None = None,
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the closing pads meet the object, for TCP poses ``T_obj_tcp`` (m, 4, 4) (object frame) and
    pad openings ``opening`` (m,).

    Returns ``(reach, align, patch)``, each (m, 2) for the +x and −x pad: ``reach`` = how far (m) the
    object extends towards that pad inside the pad's sweep (|y| ≤ pad half width, |z − z_pad| ≤ pad half
    length; −1 when nothing lies there); ``align`` = mean ``n · (±x)`` of the surface normals of its contact
    patch (the samples within :data:`PATCH_DEPTH` of the reach; 1 = a face square to the closing axis);
    ``patch`` = the patch's smaller extent (m) across the pad (along y and z).

    ``model`` may be a :class:`ContactSet` of several objects, with ``which`` (m,) each pose's object in it.
    """
    pads = pads or pad_geometry()
    cs = model if isinstance(model, ContactSet) else ContactSet.of([model])
    which = np.zeros(len(T_obj_tcp), np.int64) if which is None else np.asarray(which, np.int64)
    zp = _pad_z(pads, np.asarray(opening, float))
    return _pad_contacts_kernel(cs.points, cs.normals, cs.cell_start, cs.cell_center, cs.cell_radius,
                                cs.cell_points, cs.cells_of, which, np.ascontiguousarray(T_obj_tcp, float), zp,
                                pads.half_y, pads.half_z, PATCH_DEPTH)


@dataclass(frozen=True)
class ContactSet:
    """Several :class:`ContactModel` s concatenated, so one kernel call serves a batch over several objects:
    object ``k`` owns cells ``cells_of[k] : cells_of[k + 1]``; cell and sample indices are global."""

    points: np.ndarray
    normals: np.ndarray
    cell_start: np.ndarray
    cell_center: np.ndarray
    cell_radius: np.ndarray
    cell_points: np.ndarray
    cells_of: np.ndarray
    #: Convex parts: object ``k`` owns parts ``parts_of[k] : parts_of[k + 1]`` (global plane rows).
    plane_n: np.ndarray
    plane_b: np.ndarray
    part_start: np.ndarray
    parts_of: np.ndarray
    part_center: np.ndarray
    part_radius: np.ndarray

    @classmethod
    def of(cls, models: Sequence[ContactModel]) -> "ContactSet":
        key = tuple(id(m) for m in models)
        if key in _SETS:
            return _SETS[key][1]
        n_pts = np.cumsum([0] + [len(m.points) for m in models])
        n_cells = np.cumsum([0] + [len(m.cell_radius) for m in models])
        n_planes = np.cumsum([0] + [len(m.plane_b) for m in models])
        out = cls(
            np.ascontiguousarray(np.concatenate([m.points for m in models])),
            np.ascontiguousarray(np.concatenate([m.normals for m in models])),
            np.concatenate([m.cell_start[:-1] + n_pts[k] for k, m in enumerate(models)] + [[n_pts[-1]]]),
            np.ascontiguousarray(np.concatenate([m.cell_center for m in models])),
            np.concatenate([m.cell_radius for m in models]),
            np.concatenate([m.cell_points + n_pts[k] for k, m in enumerate(models)]),
            n_cells.astype(np.int64),
            np.ascontiguousarray(np.concatenate([m.plane_n for m in models]), float),
            np.ascontiguousarray(np.concatenate([m.plane_b for m in models]), float),
            np.concatenate([m.part_start[:-1] + n_planes[k] for k, m in enumerate(models)]
                           + [[n_planes[-1]]]).astype(np.int64),
            np.cumsum([0] + [len(m.part_start) - 1 for m in models]).astype(np.int64),
            np.ascontiguousarray(np.concatenate([m.part_center for m in models]), float),
            np.concatenate([m.part_radius for m in models]).astype(float),
        )
        _SETS[key] = (models, out)  # the models are kept so their ids stay theirs
        return out


_SETS: dict[tuple[int, ...], tuple] = {}


@njit
def _pad_contacts_kernel(P, N, cell_start, cell_c, cell_r, cell_pts, cells_of, which, T, zp, hy, hz, depth):
    """:func:`pad_contacts` for every pose ``e`` against object ``which[e]`` of the set.  Cells whose
    bounding sphere lies outside the pad's sweep are skipped whole (the sweep test of their samples could
    only fail); the samples kept are then visited in ascending order, so the sums are those of a pass over
    every sample."""
    m = T.shape[0]
    reach = np.full((m, 2), -1.0)
    align = np.zeros((m, 2))
    patch = np.zeros((m, 2))
    sel = np.empty(P.shape[0], np.int64)
    for e in range(m):
        px, py, pz = T[e, 0, 3], T[e, 1, 3], T[e, 2, 3]
        k = 0
        ob = which[e]
        for c in range(cells_of[ob], cells_of[ob + 1]):
            dx, dy, dz = cell_c[c, 0] - px, cell_c[c, 1] - py, cell_c[c, 2] - pz
            r = cell_r[c] + 1e-9
            y = dx * T[e, 0, 1] + dy * T[e, 1, 1] + dz * T[e, 2, 1]
            if abs(y) > hy + r:
                continue
            z = dx * T[e, 0, 2] + dy * T[e, 1, 2] + dz * T[e, 2, 2]
            if abs(z - zp[e]) > hz + r:
                continue
            for q in range(cell_start[c], cell_start[c + 1]):
                j = cell_pts[q]
                dx, dy, dz = P[j, 0] - px, P[j, 1] - py, P[j, 2] - pz
                y = dx * T[e, 0, 1] + dy * T[e, 1, 1] + dz * T[e, 2, 1]
                if abs(y) > hy:
                    continue
                z = dx * T[e, 0, 2] + dy * T[e, 1, 2] + dz * T[e, 2, 2]
                if abs(z - zp[e]) > hz:
                    continue
                x = dx * T[e, 0, 0] + dy * T[e, 1, 0] + dz * T[e, 2, 0]
                sel[k] = j
                k += 1
                if x > 0.0:
                    reach[e, 0] = max(reach[e, 0], x)
                else:
                    reach[e, 1] = max(reach[e, 1], -x)
        if k == 0:
            continue
        chosen = np.sort(sel[:k])
        for side in range(2):
            s = 1.0 if side == 0 else -1.0
            r = reach[e, side]
            if r <= 0.0:
                continue
            cnt = 0
            acc = 0.0
            ylo = zlo = 1e9
            yhi = zhi = -1e9
            for i in range(k):
                j = chosen[i]
                dx, dy, dz = P[j, 0] - px, P[j, 1] - py, P[j, 2] - pz
                x = dx * T[e, 0, 0] + dy * T[e, 1, 0] + dz * T[e, 2, 0]
                if s * x < r - depth or s * x <= 0.0:
                    continue
                acc += s * (N[j, 0] * T[e, 0, 0] + N[j, 1] * T[e, 1, 0] + N[j, 2] * T[e, 2, 0])
                y = dx * T[e, 0, 1] + dy * T[e, 1, 1] + dz * T[e, 2, 1]
                z = dx * T[e, 0, 2] + dy * T[e, 1, 2] + dz * T[e, 2, 2]
                ylo, yhi, zlo, zhi = min(ylo, y), max(yhi, y), min(zlo, z), max(zhi, z)
                cnt += 1
            align[e, side] = acc / cnt
            patch[e, side] = min(yhi - ylo, zhi - zlo)
    return reach, align, patch


@dataclass(frozen=True)
class ContactThresholds:
    """Thresholds of the contact rule (``EnvConfig.close_*``, :class:`KinematicJudge`)."""

    max_penetration: float = 0.006
    min_alignment: float = 0.3
    min_patch: float = 0.003
    slack: float = 0.003

    @classmethod
    def of(cls, cfg) -> "ContactThresholds":
        return cls(cfg.close_max_penetration, cfg.close_min_alignment, cfg.close_min_patch,
                   cfg.close_contact_slack)


def contact_step(touched: np.ndarray, reach: np.ndarray, align: np.ndarray, patch: np.ndarray,
                 opening: np.ndarray, th: ContactThresholds, hold_min_opening: float):
    """One closing step of the contact rule for envs not yet decided.

    ``touched`` (m, 2) is updated in place: a pad touches once the object reaches its face
    (``reach ≥ opening / 2 − slack``).  Returns ``(decided, ok)`` (m,): decided when both pads touch;
    ok = the opening at contact ``min(opening, reach₊ + reach₋) ≥ hold_min_opening`` ∧ both patches aligned
    (``align ≥ min_alignment``) ∧ both at least ``min_patch`` across.
    """
    touched |= reach >= (0.5 * opening - th.slack)[:, None]
    decided = touched.all(axis=1)
    width = np.minimum(opening, np.maximum(reach, 0.0).sum(axis=1))
    ok = (decided & (width >= hold_min_opening) & (align.min(axis=1) >= th.min_alignment)
          & (patch.min(axis=1) >= th.min_patch))
    return decided, ok


class KinematicJudge:
    """The training judge of a closure: cheap (numpy + one numba kernel, no MuJoCo stepping), calibrated
    against :class:`PhysicsJudge` (``python -m karl.bench.judge_calibration``).

    Rule ``contact`` (``close_rule``, the default) replays what decides the physics closure, on the *true*
    object pose and the object's own geometry (:class:`ContactModel`: surface samples every 3 mm with
    their normals, and its convex collision parts).  With ``T = T_obj_tcp`` the TCP pose in the object
    frame at a closing step, ``o = stroke − speed · (t + Δt)`` the pads' opening (``t`` s into CLOSING,
    the physics session is one control period ahead), ``z_pad(o)`` the pads' centre along the approach
    (they move along their chord) and the pad's sweep ``Σ = {|y| ≤ 11 mm, |z − z_pad| ≤ 18.75 mm}``:

    1. **fingers not inside** (first closing step): ``pen = max over finger samples of depth inside the
       object ≤ close_max_penetration`` (physics: ``fingers_inside_object``, 1 cm of contact depth);
    2. **both pads meet the object**: pad ± has touched once ``r± = max{±x : sample in Σ, ±x > 0} ≥ o/2
       − close_contact_slack`` at some step (touches are kept: physics carries the object along its script
       until both pads touch, then releases it); the closure is decided at the first step both have
       touched, failed if that never happens during CLOSING (physics: ``no_contact`` / ``one_pad``);
    3. **a grip that holds**, at that step: the opening ``min(o, r₊ + r₋) ≥ hold_min_opening`` (6 mm),
       each pad's contact patch (samples in Σ within 3 mm of ``r±``) faces it
       (``mean(±n_x) ≥ close_min_alignment``: a wedge or an edge squirts out, physics drops it) and is
       at least ``close_min_patch`` across in y and z (a corner or rim slips).

    What comes after the pads closed (the policy's motion during the rest of CLOSING, settle, lift and
    hold) is not judged: physics then carries the object in the hand.

    Rule ``keypoints`` (the first milestone's): at every closing step all 4 gripper keypoints within
    ``close_distance`` of the grasp keypoints on the true pose (up to symmetry) and the TCP–object speed
    below ``close_max_rel_speed``.  The curriculum's early stages loosen ``close_distance``, which only
    this rule reads.

    Measured (``python -m karl.bench.judge_calibration``; thresholds fitted on the even episodes of seed 0,
    measured on 2463 fresh closures of seed 1 with the physics judge deciding them inside the episodes:
    curriculum ``karl`` stage 5 env — W_KARL, 20 Hz, cell-safe limits, random start, blackouts —, motions
    linear 0.5 / random 0.3 / linear_fast 0.2, objects cylinder, soda can, cereal box, coffee cup, milk
    carton, proc box 0, proc cylinder 1, proc blob 0, 64 episodes each per controller), disagreement
    with the physics verdict, % [Wilson 95 %]:

    ====================  ======  =====================  =====================
    controller            closes  ``keypoints`` (before)  ``contact`` (shipped)
    ====================  ======  =====================  =====================
    PBVS                     471     7.4 [5.4, 10.2]         4.5 [2.9, 6.7]
    PBVS perturbed           821    33.4 [30.2, 36.7]       17.2 [14.7, 19.9]
    KARL policy              587    39.9 [36.0, 43.9]       11.9 [9.5, 14.8]
    KARL policy, sampled     584    38.2 [34.3, 42.2]       14.9 [12.2, 18.0]
    pooled                  2463    31.1 [29.3, 33.0]       13.0 [11.7, 14.3]
    ====================  ======  =====================  =====================

    Pooled confusion of the contact rule (kinematic/physics): pass/pass 1205, pass/fail 198, fail/pass 121,
    fail/fail 939.  Most of its pass/fail cases are grips physics drops after the pads closed (released,
    then ``no_contact``; ``not_lifted``): it errs on the optimistic side.  The physics judge repeats itself
    on 99.4 % of closures [99.0, 99.6] when the object starts 0.5 mm (σ per axis) elsewhere, so the rest
    is the rule's, not physics noise.  The 5 % target is met for PBVS only.  Cost: ≈ 0.5 ms per 128-env
    batch step while a few envs close (numba kernel over the ≈ 2.5–20 k surface samples), no MuJoCo.
    """

    def __init__(self, n: int, close_distance: float, max_rel_speed: float) -> None:
        self.close_distance = close_distance
        self.max_rel_speed = max_rel_speed
        self.ok = np.zeros(n, bool)
        self.worst_err = np.zeros(n)  # m, largest keypoint error seen during the closure
        # contact rule state
        self.first = np.zeros(n, bool)  # the next observed step is the closure's first
        self.decided = np.zeros(n, bool)
        self.touched = np.zeros((n, 2), bool)
        self.penetration = np.zeros(n)  # m, fingers inside the object at the first step
        self.contact_opening = np.full(n, np.nan)  # m, pad opening when both pads touched
        self._contact_sets: dict[tuple[str, ...], ContactSet] = {}

    def begin(self, idx: np.ndarray) -> None:
        self.ok[idx] = True
        self.worst_err[idx] = 0.0
        self.first[idx] = True
        self.decided[idx] = False
        self.touched[idx] = False
        self.penetration[idx] = 0.0
        self.contact_opening[idx] = np.nan

    def observe(self, closing: np.ndarray, err_true: np.ndarray, rel_speed: np.ndarray, *,
                T_world_tcp: np.ndarray | None = None, T_world_obj: np.ndarray | None = None,
                phase_t: np.ndarray | None = None, dt: float | None = None, obj=None, cfg=None,
                object_id: np.ndarray | None = None) -> None:
        """One CLOSING step: keypoint error (m) on the true pose and TCP–object speed (m/s) (``keypoints``
        rule); the TCP and true object poses (N, 4, 4), seconds into CLOSING, the control period, the
        object (its :class:`ContactModel`) and the env config (rule, thresholds) for the ``contact`` rule.
        Without them (or with ``cfg.close_rule == "keypoints"``) the keypoint rule decides.

        A batch over several objects passes ``obj`` as the list of objects and ``object_id`` (N,), each
        env's index into it: the contact rule then runs once per object over its closing envs."""
        closing = np.asarray(closing, bool)
        self.worst_err = np.where(closing, np.maximum(self.worst_err, err_true), self.worst_err)
        rule = getattr(cfg, "close_rule", "keypoints") if T_world_tcp is not None else "keypoints"
        if rule == "keypoints":
            good = (err_true < self.close_distance) & (rel_speed < self.max_rel_speed)
            self.ok = np.where(closing, self.ok & good, self.ok)
            self.first[closing] = False
            return
        first = closing & self.first
        self.ok[first] = False  # pending until both pads touch
        self.first[closing] = False
        e = np.flatnonzero(closing & ~self.decided)
        if e.size == 0:
            return
        pads = pad_geometry()
        th = ContactThresholds.of(cfg)
        objs, k_of = ([obj], None) if object_id is None else (obj, np.asarray(object_id)[e])
        T = invert(T_world_obj[e]) @ T_world_tcp[e]  # T_obj_tcp: TCP poses in the object frame
        f = first[e]
        names = tuple(ob.name for ob in objs)
        cset = self._contact_sets.get(names)
        if cset is None:  # one kernel call over every object's closing envs
            cset = self._contact_sets[names] = ContactSet.of([contact_model(ob) for ob in objs])
        if f.any():
            pen = finger_penetration(cset, T[f], pads, which=None if k_of is None else k_of[f])
            self.penetration[e[f]] = pen
            deep = np.flatnonzero(f)[pen > th.max_penetration]  # positions in e
            self.decided[e[deep]] = True  # fails: ok stays False
            keep = np.ones(e.size, bool)
            keep[deep] = False
            e, T = e[keep], T[keep]
            k_of = None if k_of is None else k_of[keep]
            if e.size == 0:
                return
        o = pad_opening(pads, np.asarray(phase_t, float)[e] + dt)
        reach, align, patch = pad_contacts(cset, T, o, pads, which=k_of)
        touched = self.touched[e]
        decided, ok = contact_step(touched, reach, align, patch, o, th, pads.hold_min_opening)
        self.touched[e] = touched
        self.decided[e] = decided
        self.ok[e] = ok
        self.contact_opening[e[decided]] = o[decided]


class PhysicsJudge:
    """One MuJoCo physics session per closing env, stepped with the env (module docstring).

    ``world`` picks the physics world (:class:`~karl.sim.grasp_physics.GraspPhysics`): ``"arm"`` (the
    full UR5e on its joint servos) or ``"hand"`` (the gripper alone on the commanded flange pose).
    """

    def __init__(self, obj, scene: str, world: str = "arm") -> None:
        from karl.sim.grasp_physics import GraspPhysics

        self.world = GraspPhysics(obj, scene, world=world)
        self.sessions: dict[int, object] = {}
        self.z_start: dict[int, float] = {}
        self.reasons: dict[int, str] = {}

    @property
    def closing_time(self) -> float:
        return float(self.world.closing_time)

    def begin(self, i: int, q, qvel, p_obj, q_obj, v_obj, w_obj) -> None:
        self.sessions[i] = self.world.begin(q, qvel, p_obj, q_obj, v_obj, w_obj)
        self.z_start[i] = float(p_obj[2])

    def advance(self, i: int, q_next, dt: float, close: bool, p_obj, q_obj, v_obj, w_obj):
        return self.sessions[i].advance(q_next, dt, close, p_obj, q_obj, v_obj, w_obj)  # its state()

    def state(self, i: int):
        return self.sessions[i].state()

    def closure_holds(self, i: int) -> bool:
        """End of CLOSING: every test of :func:`~karl.sim.grasp_physics.judge_hold` but the rise
        (both pads on the object, opening within [hold minimum, stroke], fingers did not start
        inside the object, state finite, no MuJoCo warning)."""
        from karl.sim.grasp_physics import judge_hold

        st = self.sessions[i].state()
        v = judge_hold(st, st.object_height - 1.0, None)  # a rise of 1 m: only the other tests count
        self.reasons[i] = "closure:" + v.reason
        return bool(v.held)

    def hold_verdict(self, i: int) -> bool:
        from karl.sim.grasp_physics import judge_hold

        v = judge_hold(self.sessions[i].state(), self.z_start[i], None)
        self.reasons[i] = v.reason
        return bool(v.held)

    def end(self, i: int) -> None:
        self.sessions.pop(i, None)
        self.z_start.pop(i, None)

    def end_all(self, idx) -> None:
        for i in np.asarray(idx).reshape(-1).tolist():
            self.end(int(i))


class SlotPhysicsJudges:
    """:class:`PhysicsJudge`'s interface for a batch over several objects: one judge per object, made
    the first time one of its env slots closes; env slot ``i`` is judged by ``object_id[i]``'s.

    ``sessions`` and ``reasons`` are merged views (keyed by env slot) of the judges' own.
    """

    def __init__(self, objects: list, object_id: np.ndarray, scene: str, world: str = "arm") -> None:
        self.objects = list(objects)
        self.object_id = np.asarray(object_id, int)
        self.scene, self.world_name = scene, world
        self.judges: dict[int, PhysicsJudge] = {}

    def judge_of(self, i: int) -> PhysicsJudge:
        """The judge of env slot ``i``'s object (created on first use)."""
        k = int(self.object_id[i])
        if k not in self.judges:
            self.judges[k] = PhysicsJudge(self.objects[k], self.scene, world=self.world_name)
        return self.judges[k]

    @property
    def closing_time(self) -> float:
        """s for the 2F-85 to close its stroke (the robot's, the same for every object)."""
        from karl.sim.config import load_robot_config

        g = load_robot_config().gripper
        return g.stroke / g.speed

    @property
    def sessions(self) -> dict[int, object]:
        return {i: s for j in self.judges.values() for i, s in j.sessions.items()}

    @property
    def reasons(self) -> dict[int, str]:
        return {i: r for j in self.judges.values() for i, r in j.reasons.items()}

    def begin(self, i: int, q, qvel, p_obj, q_obj, v_obj, w_obj) -> None:
        self.judge_of(i).begin(i, q, qvel, p_obj, q_obj, v_obj, w_obj)

    def advance(self, i: int, q_next, dt: float, close: bool, p_obj, q_obj, v_obj, w_obj):
        return self.judge_of(i).advance(i, q_next, dt, close, p_obj, q_obj, v_obj, w_obj)

    def state(self, i: int):
        return self.judge_of(i).state(i)

    def closure_holds(self, i: int) -> bool:
        return self.judge_of(i).closure_holds(i)

    def hold_verdict(self, i: int) -> bool:
        return self.judge_of(i).hold_verdict(i)

    def end(self, i: int) -> None:
        k = int(self.object_id[i])
        if k in self.judges:
            self.judges[k].end(i)

    def end_all(self, idx) -> None:
        for i in np.asarray(idx).reshape(-1).tolist():
            self.end(int(i))
