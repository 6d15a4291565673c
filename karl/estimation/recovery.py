"""Recovery view target: where the camera should look to re-acquire a lost object.

KARL §IV-B: "we sample from the uncertain pose estimates a pose that maximizes the expected view of
the uncertain regions so that the camera can get the object back in view".  :func:`view_target`
does that as a pure function: given samples of the object position from the belief (world frame),
the current camera pose and a frustum, it keeps the camera position and rotates the camera (by the
smallest rotation of its optical axis) to look at the point that maximises the fraction of samples
inside the frustum — a Monte-Carlo estimate of the probability that the object is in view.

Camera conventions (``T_world_cam``): ``"opencv"`` — x right, y down, optical axis +z (default);
``"mujoco"`` — x right, y up, optical axis −z (MuJoCo/OpenGL cameras).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from karl.errors import KarlError
from karl.geometry import quat_to_mat, rotvec_to_quat

FloatArray = NDArray[np.float64]
CameraConvention = Literal["opencv", "mujoco"]


class ViewTargetError(KarlError):
    """Bad inputs to the view-target computation (shapes, FoV, empty sample set)."""


@dataclass(frozen=True)
class ViewTarget:
    """Result of :func:`view_target`."""

    p_world_look: FloatArray
    """Point to look at (3,), m, world."""
    T_world_cam_target: FloatArray
    """Desired camera pose (4, 4): the current position, rotated to look at ``p_world_look``."""
    frac_in_view: float
    """Fraction of the belief samples inside the target frustum (expected P(object in view))."""
    frac_in_view_current: float
    """The same fraction for the current camera pose."""
    rotation_rad: float
    """Angle of the rotation from the current to the target camera orientation, rad."""


def _axes(convention: str) -> tuple[FloatArray, float]:
    if convention == "opencv":
        return np.array([0.0, 0.0, 1.0]), 1.0
    if convention == "mujoco":
        return np.array([0.0, 0.0, -1.0]), -1.0
    raise ViewTargetError(f"unknown camera convention {convention!r}; allowed: 'opencv', 'mujoco'")


def in_view_mask(
    p_world: ArrayLike,
    R_world_cam: ArrayLike,
    p_world_cam: ArrayLike,
    fov_h: float,
    fov_v: float,
    near: float,
    far: float,
    convention: CameraConvention = "opencv",
) -> NDArray[np.bool_]:
    """Which points lie inside the frustum(s).

    ``p_world`` (M, 3) m; ``R_world_cam`` (..., 3, 3) and ``p_world_cam`` (3,) m (the camera
    position); ``fov_h``/``fov_v`` full horizontal/vertical field of view, rad; ``near``/``far``
    m along the optical axis.  Returns (..., M) bool.
    """
    _, sign = _axes(convention)
    d = np.asarray(p_world, dtype=float) - np.asarray(p_world_cam, dtype=float)
    # p_cam = R_world_camᵀ (p_world − p_world_cam)
    pc = np.einsum("...ji,mj->...mi", np.asarray(R_world_cam, dtype=float), d)
    depth = sign * pc[..., 2]
    th, tv = np.tan(0.5 * fov_h), np.tan(0.5 * fov_v)
    return (
        (depth >= near) & (depth <= far)
        & (np.abs(pc[..., 0]) <= depth * th) & (np.abs(pc[..., 1]) <= depth * tv)
    )


def _align_rotations(
    a: FloatArray, d: FloatArray, fallback_axis: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Smallest rotations (C, 3, 3) taking unit vector ``a`` (3,) onto unit vectors ``d`` (C, 3), and
    their angles (C,)."""
    c = np.cross(a, d)
    s = np.linalg.norm(c, axis=-1)
    cos = np.clip(d @ a, -1.0, 1.0)
    ang = np.arctan2(s, cos)
    axis = np.where((s > 1e-12)[:, None], c / np.maximum(s, 1e-300)[:, None], fallback_axis)
    return quat_to_mat(rotvec_to_quat(axis * ang[:, None])), ang


def view_target(
    p_world_samples: ArrayLike,
    T_world_cam: ArrayLike,
    fov_h: float,
    fov_v: float,
    near: float,
    far: float,
    *,
    convention: CameraConvention = "opencv",
    max_candidates: int = 256,
    refine_iters: int = 3,
) -> ViewTarget:
    """Camera orientation that maximises the expected fraction of belief samples in view.

    :param p_world_samples: (M, 3) object positions sampled from the belief, m, world (e.g.
        ``PoseEKF.sample(...)[0]``).
    :param T_world_cam: (4, 4) current camera pose; its position is kept.
    :param fov_h: full horizontal field of view, rad.
    :param fov_v: full vertical field of view, rad.
    :param near: near plane, m.  :param far: far plane, m.
    :param convention: camera axis convention of ``T_world_cam`` (module docstring).
    :param max_candidates: look-at candidates taken from the samples (evenly strided), besides the
        sample mean and the current optical axis.
    :param refine_iters: re-centre on the centroid of the in-view samples this many times.

    Candidates are evaluated by counting samples inside the rotated frustum; ties go to the
    smallest camera rotation.  The winner is then re-centred on the centroid of its in-view samples
    while that keeps the count (margin for the true object).  Deterministic (no RNG).
    """
    P = np.asarray(p_world_samples, dtype=float)
    if P.ndim != 2 or P.shape[1] != 3 or P.shape[0] == 0:
        raise ViewTargetError(f"p_world_samples must be (M, 3) with M > 0, got {P.shape}")
    P = P[np.isfinite(P).all(-1)]
    if P.shape[0] == 0:
        raise ViewTargetError("p_world_samples has no finite row")
    T = np.asarray(T_world_cam, dtype=float)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ViewTargetError(f"T_world_cam must be a finite (4, 4) pose, got shape {T.shape}")
    if not (0.0 < fov_h < np.pi and 0.0 < fov_v < np.pi and 0.0 <= near < far):
        raise ViewTargetError(f"bad frustum fov_h={fov_h}, fov_v={fov_v}, near={near}, far={far}")
    axis_cam, _ = _axes(convention)
    R0 = T[:3, :3]
    c0 = T[:3, 3]
    a_world = R0 @ axis_cam  # current optical axis, world
    up_world = R0[:, 1]  # ⟂ optical axis: fallback for a 180° turn

    def evaluate(points: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        d = points - c0
        n = np.linalg.norm(d, axis=-1)
        good = n > 1e-9
        d = np.where(good[:, None], d / np.where(good, n, 1.0)[:, None], a_world)
        Ra, ang = _align_rotations(a_world, d, up_world)
        Rn = Ra @ R0  # (C, 3, 3)
        frac = in_view_mask(P, Rn, c0, fov_h, fov_v, near, far, convention).mean(-1)
        return frac, ang, Rn

    stride = max(1, int(np.ceil(P.shape[0] / max(1, max_candidates))))
    cands = np.vstack([c0 + a_world, P.mean(0), P[::stride]])
    frac, ang, Rn = evaluate(cands)
    best = int(np.lexsort((ang, -frac))[0])
    look, f_best, a_best, R_best = cands[best], frac[best], ang[best], Rn[best]
    for _ in range(refine_iters):
        inside = in_view_mask(P, R_best, c0, fov_h, fov_v, near, far, convention)
        if not inside.any():
            break
        centroid = P[inside].mean(0)
        f2, a2, R2 = evaluate(centroid[None])
        if f2[0] >= f_best:  # centre the in-view samples (margin) as long as none are lost
            moved = np.linalg.norm(centroid - look)
            look, f_best, a_best, R_best = centroid, f2[0], a2[0], R2[0]
            if moved < 1e-6:
                break
        else:
            break
    f_cur = float(in_view_mask(P, R0, c0, fov_h, fov_v, near, far, convention).mean())
    if best == 0 and np.allclose(look, c0 + a_world):
        # keep looking straight ahead: the look-at point on the axis at the samples' mean depth
        depth = float(np.clip((P - c0) @ a_world, near, far).mean())
        look = c0 + depth * a_world
    T_target = np.eye(4)
    T_target[:3, :3] = R_best
    T_target[:3, 3] = c0
    return ViewTarget(
        p_world_look=np.asarray(look, dtype=float),
        T_world_cam_target=T_target,
        frac_in_view=float(f_best),
        frac_in_view_current=f_cur,
        rotation_rad=float(a_best),
    )


@dataclass(frozen=True)
class LookAtGains:
    """Gains and limits of :func:`look_at_twist` (``EnvConfig.look_at``)."""

    standoff_min: float = 0.30
    """Camera-to-look-point distance with a certain belief, m."""
    standoff_max: float = 0.50
    """The largest distance the camera backs off to, m."""
    standoff_gain: float = 1.0
    """Extra distance per metre of the belief's 3σ position radius (m / m)."""
    k_p: float = 1.5
    """Proportional gain on the distance error, 1/s."""
    k_r: float = 2.5
    """Proportional gain on the optical axis' misalignment, 1/s."""
    v_max: float = 0.25
    """Camera speed cap, m/s (the motion-limit profile still applies after it)."""
    w_max: float = 1.0
    """Angular speed cap, rad/s."""

    def validate(self) -> None:
        if not 0.0 < self.standoff_min <= self.standoff_max <= 2.0 or self.standoff_gain < 0.0:
            raise ViewTargetError(
                "look_at standoff must satisfy 0 < standoff_min ≤ standoff_max ≤ 2 m and standoff_gain ≥ 0 "
                f"(got {self.standoff_min}, {self.standoff_max}, {self.standoff_gain})")
        for name in ("k_p", "k_r", "v_max", "w_max"):
            if not getattr(self, name) > 0.0:
                raise ViewTargetError(f"look_at {name} must be positive (got {getattr(self, name)})")


def look_at_twist(
    T_world_cam: ArrayLike,
    p_world_tcp: ArrayLike,
    p_world_look: ArrayLike,
    v_world_look: ArrayLike,
    pos_sigma3: ArrayLike,
    gains: LookAtGains | None = None,
) -> FloatArray:
    """TCP twists (N, 6) ``[v; ω]`` (world frame, m/s and rad/s) that turn each wrist camera towards a
    point and hold it at a standoff — the scripted re-acquisition of a lost object (``lost_control =
    "look_at"`` in the env, ``docs/task.md``).

    With the camera at ``c`` with optical axis ``z_c`` (OpenCV: the third column of ``R_world_cam``), the
    point ``m`` (the EKF mean), ``u = (m − c) / ‖m − c‖`` and the standoff
    ``d* = clip(standoff_min + standoff_gain · 3σ, standoff_min, standoff_max)``:

        ω     = k_r · (z_c × u)                           (turns z_c onto u; ‖ω‖ ≤ w_max)
        v_cam = k_p · (‖m − c‖ − d*) · u + v_m            (radial only; ‖v_cam‖ ≤ v_max)
        v     = v_cam + ω × (p_tcp − c)                   (the rigid hand's TCP velocity)

    The camera moves only along the line of sight, so the open fingers move away from (or straight
    towards) the believed object rather than across it; a wider belief backs the camera off so that its
    frustum takes in more of it.  ``v_m`` (the EKF's velocity, NaN → 0) keeps a moving belief at the
    standoff.

    :param T_world_cam: (N, 4, 4) camera poses, OpenCV axes.
    :param p_world_tcp: (N, 3) TCP positions, m.
    :param p_world_look: (N, 3) points to look at, m.
    :param v_world_look: (N, 3) their velocities, m/s.
    :param pos_sigma3: (N,) the belief's 3σ position radius, m (NaN or inf → ``standoff_max``).
    """
    g = gains or LookAtGains()
    T = np.asarray(T_world_cam, float)
    c, z_c = T[:, :3, 3], T[:, :3, 2]
    to = np.asarray(p_world_look, float) - c
    dist = np.linalg.norm(to, axis=1)
    u = to / np.maximum(dist, 1e-9)[:, None]
    sig = np.nan_to_num(np.asarray(pos_sigma3, float), nan=np.inf, posinf=np.inf)
    d_star = np.clip(g.standoff_min + g.standoff_gain * np.minimum(sig, 10.0), g.standoff_min, g.standoff_max)
    v_cam = g.k_p * (dist - d_star)[:, None] * u + np.nan_to_num(np.asarray(v_world_look, float))
    w = g.k_r * np.cross(z_c, u)
    v_cam *= np.minimum(1.0, g.v_max / (np.linalg.norm(v_cam, axis=1, keepdims=True) + 1e-12))
    w *= np.minimum(1.0, g.w_max / (np.linalg.norm(w, axis=1, keepdims=True) + 1e-12))
    v = v_cam + np.cross(w, np.asarray(p_world_tcp, float) - c)
    return np.concatenate([v, w], axis=1)


def look_at_joint_velocities(
    q: ArrayLike,
    T_tool0_tcp: ArrayLike,
    T_world_cam: ArrayLike,
    p_world_tcp: ArrayLike,
    p_world_look: ArrayLike,
    v_world_look: ArrayLike,
    pos_sigma3: ArrayLike,
    gains: LookAtGains | None = None,
) -> FloatArray:
    """Joint speeds (N, 6) rad/s of the look-at servo for arms at ``q`` (N, 6) rad: :func:`look_at_twist`'s
    TCP twist by damped least squares on the TCP Jacobian
    (:func:`karl.sim.kinematics.dls_joint_velocities`).  The caller's motion-limit profile bounds them."""
    from karl.sim.kinematics import dls_joint_velocities, tcp_jacobian

    twist = look_at_twist(T_world_cam, p_world_tcp, p_world_look, v_world_look, pos_sigma3, gains)
    return dls_joint_velocities(tcp_jacobian(q, np.asarray(T_tool0_tcp, float)), twist)
