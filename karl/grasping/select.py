"""Grasp selection (``SelectBestGrasp`` of the paper): the closest reachable pool grasp, with hysteresis.

Distance between the current TCP pose and a candidate grasp pose (both world frame)::

    D = |p_tcp - p_grasp| + rot_weight * min(angle(R_tcp, R_grasp), angle(R_tcp, R_grasp F))

with ``F`` = rotation of π about the TCP z axis: the 2F-85 is the same gripper after it
(the fingers swap), so a grasp and its flip are one grasp.  Units: metres, ``rot_weight``
in m/rad.  The returned target pose is the closer of the two variants.

Reachable (all in the world frame, table top at ``table_height``):

* the approach (TCP z) points at most ``max_approach_up_deg`` above the horizontal: no
  grasps from below the table;
* the TCP is at least ``min_tcp_height`` above the table, the gripper base (``tcp_offset``
  behind the TCP along the approach) at least ``min_palm_height``;
* the TCP lies within ``reach_radius`` of the robot base (a sphere standing in for the
  UR5e's joint limits; pass ``reach_fn`` for an exact test, e.g. IK).

Hysteresis: the current grasp is kept while it stays reachable unless another one is
closer by more than ``hysteresis`` (m-equivalent), so the target does not flicker between
two nearly equidistant grasps from one control step to the next.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from karl.geometry.jit import njit, njit_helper

#: Rotation of π about the TCP z axis (the 2F-85's symmetry).
FLIP_Z = np.diag([-1.0, -1.0, 1.0, 1.0])


@dataclass(frozen=True)
class GraspSelectionConfig:
    """Parameters of :func:`select_grasps` (m, m/rad, deg)."""

    rot_weight: float = 0.1  # m per rad: 90° counts like 15.7 cm
    hysteresis: float = 0.02  # m-equivalent margin before switching grasps
    max_approach_up_deg: float = 10.0  # approach may point at most this far above horizontal
    table_height: float = 0.0  # m, world z of the table top
    min_tcp_height: float = 0.005  # m above the table
    min_palm_height: float = 0.02  # m above the table, for the gripper base origin
    tcp_offset: float = 0.137  # m, TCP ahead of the gripper base along the approach (2F-85)
    robot_base: tuple[float, float, float] = (0.0, 0.0, 0.0)
    reach_radius: float = 0.85  # m, UR5e reach
    score_weight: float = 0.0  # m-equivalent bonus per unit of grasp score (0 = distance only)

    def validate(self) -> None:
        if self.rot_weight < 0 or self.hysteresis < 0 or self.reach_radius <= 0:
            raise ValueError("rot_weight and hysteresis must be ≥ 0, reach_radius > 0")


def _check_T(name: str, T: np.ndarray, lead: tuple[int, ...] | None = None) -> np.ndarray:
    T = np.asarray(T, float)
    if T.shape[-2:] != (4, 4) or (lead is not None and T.shape[:-2] != lead):
        want = "(" + ", ".join(map(str, lead or ("...",))) + ", 4, 4)"
        raise ValueError(f"{name} must have shape {want}, got {T.shape}")
    return T


def grasp_distances(
    T_world_tcp: np.ndarray, T_world_grasp: np.ndarray, rot_weight: float
) -> tuple[np.ndarray, np.ndarray]:
    """Flip-symmetric SE(3) distances.

    Args:
        T_world_tcp: (N, 4, 4) current TCP poses.
        T_world_grasp: (N, G, 4, 4) candidate grasp poses.
        rot_weight: m per rad.
    Returns:
        D (N, G) distances and flip (N, G) bool: the flipped variant is the closer one.
    """
    dp = np.linalg.norm(T_world_grasp[..., :3, 3] - T_world_tcp[:, None, :3, 3], axis=-1)
    # c_i = <column i of R_tcp, column i of R_grasp>; trace(R_tcp^T R_grasp) = c0 + c1 + c2
    c = np.einsum("nki,ngki->ngi", T_world_tcp[:, :3, :3], T_world_grasp[..., :3, :3])
    tr = c.sum(-1)
    tr_flip = -c[..., 0] - c[..., 1] + c[..., 2]
    flip = tr_flip > tr
    ang = np.arccos(np.clip((np.maximum(tr, tr_flip) - 1.0) / 2.0, -1.0, 1.0))
    return dp + rot_weight * ang, flip


def grasp_reachable(T_world_grasp: np.ndarray, cfg: GraspSelectionConfig) -> np.ndarray:
    """(…,) bool: approach not from below, TCP and palm above the table, TCP within reach."""
    z = T_world_grasp[..., :3, 2]
    p = T_world_grasp[..., :3, 3]
    ok = z[..., 2] <= np.sin(np.deg2rad(cfg.max_approach_up_deg))
    ok &= p[..., 2] >= cfg.table_height + cfg.min_tcp_height
    palm = p - cfg.tcp_offset * z
    ok &= palm[..., 2] >= cfg.table_height + cfg.min_palm_height
    ok &= np.linalg.norm(p - np.asarray(cfg.robot_base), axis=-1) <= cfg.reach_radius
    return ok


def select_grasps(
    T_world_obj: np.ndarray,
    T_world_tcp: np.ndarray,
    T_obj_grasp: np.ndarray,
    current_idx: np.ndarray,
    cfg: GraspSelectionConfig | None = None,
    *,
    scores: np.ndarray | None = None,
    reach_fn: Callable[[np.ndarray], np.ndarray] | None = None,
    return_pose: bool = False,
):
    """Batched grasp selection for N environments over one pool of G grasps.

    Args:
        T_world_obj: (N, 4, 4) object poses.
        T_world_tcp: (N, 4, 4) current TCP poses.
        T_obj_grasp: (G, 4, 4) grasp pool (object frame).
        current_idx: (N,) grasp selected at the previous step (-1 = none).
        cfg: selection parameters.
        scores: (G,) grasp scores for ``cfg.score_weight``.
        reach_fn: optional (N, G, 4, 4) -> (N, G) bool extra reachability test.
        return_pose: also return the selected (flip-resolved) target poses.
    Returns:
        idx (N,) selected grasp per env (-1 when no grasp is reachable); with ``return_pose``,
        also T_world_grasp (N, 4, 4) (identity where idx = -1).
    """
    cfg = cfg or GraspSelectionConfig()
    T_world_obj = _check_T("T_world_obj", T_world_obj)
    N = T_world_obj.shape[0]
    T_world_tcp = _check_T("T_world_tcp", T_world_tcp, (N,))
    T_obj_grasp = _check_T("T_obj_grasp", T_obj_grasp)
    G = T_obj_grasp.shape[0]
    cur = np.asarray(current_idx, int).reshape(-1)
    if cur.shape != (N,):
        raise ValueError(f"current_idx must have shape ({N},), got {np.shape(current_idx)}")
    if G == 0:
        idx = np.full(N, -1)
        return (idx, np.broadcast_to(np.eye(4), (N, 4, 4)).copy()) if return_pose else idx
    if reach_fn is None:  # compiled loop over envs and grasps, object-frame costs
        idx, flip = _select_object_frame(T_world_obj, T_world_tcp, T_obj_grasp, cur, cfg, scores)
        if not return_pose:
            return idx
        T = T_world_obj @ _flipped(T_obj_grasp, idx, flip)
        T[idx < 0] = np.eye(4)
        return idx, T
    # an external test needs the world poses of every candidate
    T_wg = np.einsum("nij,gjk->ngik", T_world_obj, T_obj_grasp)  # (N, G, 4, 4)
    D, flip = grasp_distances(T_world_tcp, T_wg, cfg.rot_weight)
    ok = grasp_reachable(T_wg, cfg) & np.asarray(reach_fn(T_wg), bool)
    if scores is not None and cfg.score_weight:
        D = D - cfg.score_weight * np.asarray(scores, float)[None, :]
    Dm = np.where(ok, D, np.inf)
    best = np.argmin(Dm, axis=1)
    rows = np.arange(N)
    valid_cur = (cur >= 0) & (cur < G)
    cur_c = np.clip(cur, 0, G - 1)
    d_cur = np.where(valid_cur, Dm[rows, cur_c], np.inf)
    keep = np.isfinite(d_cur) & (Dm[rows, best] >= d_cur - cfg.hysteresis)
    idx = np.where(keep, cur_c, best)
    idx = np.where(np.isfinite(Dm[rows, idx]), idx, -1)
    if not return_pose:
        return idx
    T = T_world_obj @ _flipped(T_obj_grasp, idx, flip[rows, np.clip(idx, 0, G - 1)])
    T[idx < 0] = np.eye(4)
    return idx, T


def packed_grasps(T_obj_grasp: np.ndarray) -> np.ndarray:
    """(G, 12) the grasps (G, 4, 4) as the selection kernel reads them, one row each: position, approach
    axis (z), x axis, y axis (object frame).  Most grasps are ruled out by the first six values, which
    then lie in 48 contiguous bytes instead of spread over a 128-byte matrix."""
    T = np.asarray(T_obj_grasp, float).reshape(-1, 4, 4)
    return np.ascontiguousarray(np.concatenate([T[:, :3, 3], T[:, :3, 2], T[:, :3, 0], T[:, :3, 1]], axis=1))


@njit_helper
def _grasp_cost(P_og, h, w00, w01, w02, w03, w10, w11, w12, w13, w20, w21, w22, w23, p0, p1, p2, R, scores,
                score_weight, rot_weight, max_up_sin, min_tcp_z, min_palm_z, tcp_offset, b0, b1, b2, r2, bound):
    """``(cost, flip)`` of pool row ``h`` for one env (see :func:`_select_kernel`): ``inf`` when the grasp is
    unreachable or cannot cost less than ``bound``.  The checks run cheapest first: the position part of
    the cost is a lower bound of the whole (the angle term is ≥ 0), so a grasp it rules out is not tested
    for reach; then the angle's chord, a lower bound of the angle, before its ``acos``."""
    # D = |p_ot − p_og| + w · min(angle, flipped angle) − score term
    g0, g1, g2 = P_og[h, 0], P_og[h, 1], P_og[h, 2]
    dx, dy, dz = p0 - g0, p1 - g1, p2 - g2
    lo = math.sqrt(dx * dx + dy * dy + dz * dz) - score_weight * scores[h]
    if not lo < bound:
        return np.inf, False
    # reachable: approach not from below, TCP and palm above the table, TCP within reach
    zz = w20 * P_og[h, 3] + w21 * P_og[h, 4] + w22 * P_og[h, 5]
    pz = w20 * g0 + w21 * g1 + w22 * g2 + w23
    if not (zz <= max_up_sin and pz >= min_tcp_z and pz - tcp_offset * zz >= min_palm_z):
        return np.inf, False
    px = w00 * g0 + w01 * g1 + w02 * g2 + w03
    py = w10 * g0 + w11 * g1 + w12 * g2 + w13
    if (px - b0) ** 2 + (py - b1) ** 2 + (pz - b2) ** 2 > r2:
        return np.inf, False
    c0 = R[0, 0] * P_og[h, 6] + R[1, 0] * P_og[h, 7] + R[2, 0] * P_og[h, 8]
    c1 = R[0, 1] * P_og[h, 9] + R[1, 1] * P_og[h, 10] + R[2, 1] * P_og[h, 11]
    c2 = R[0, 2] * P_og[h, 3] + R[1, 2] * P_og[h, 4] + R[2, 2] * P_og[h, 5]
    tr, tr_flip = c0 + c1 + c2, c2 - c0 - c1  # traces of R_otᵀ R_og and of its flip
    x = min(max((max(tr, tr_flip) - 1.0) / 2.0, -1.0), 1.0)  # cos of the angle
    # the chord 2 sin(a / 2) = sqrt(2 (1 − cos a)) ≤ a bounds the angle from below for one sqrt
    # (shrunk by 1e-12 so that rounding cannot lift it above the acos)
    if not lo + rot_weight * (1.0 - 1e-12) * math.sqrt(2.0 * (1.0 - x)) < bound:
        return np.inf, False
    return lo + rot_weight * math.acos(x), tr_flip > tr


@njit
def _select_kernel(T_world_obj, T_world_tcp, P_og, start, count, cur, scores, score_weight, rot_weight,
                   hysteresis, max_up_sin, min_tcp_z, min_palm_z, tcp_offset, base, reach_radius):
    """:func:`select_grasps` without ``reach_fn``, one env at a time.

    Env ``n`` chooses from its own pool: rows ``start[n] : start[n] + count[n]`` of ``P_og`` (pools of
    several objects concatenated; one pool for every env is ``start = 0``, ``count = G``); ``cur``, the
    result and the hysteresis use indices into that pool, ``scores`` is indexed like ``P_og``.

    Distances are invariant under the rigid object transform, so they are computed with the TCP
    expressed in the object frame (``R_ot = R_woᵀ R_wt``, ``p_ot = R_woᵀ (p_wt − t_wo)``); the
    reachability tests need only each grasp's world approach z component and world position.
    Same distance, flip, reachability, hysteresis and first-minimum tie rule as the world-pose
    path (``tests/test_grasps_select.py`` checks the two agree).  Returns ``(idx (N,), flip (N,))``:
    the selected grasp (-1: none reachable) and whether its flipped variant is the target.

    Pruning, exact: the current grasp is scored first; only a grasp costing less than
    ``d_cur − hysteresis`` can replace it, and none costing as much as the best so far can become the best,
    so every other grasp is scored against ``min(best so far, d_cur − hysteresis)``
    (:func:`_grasp_cost`, position part first).  (Scalar indexing throughout: array views inside the
    grasp loop cost more than the arithmetic.)
    """
    N = T_world_obj.shape[0]
    idx_out = np.full(N, -1)
    flip_out = np.zeros(N, np.bool_)
    R = np.empty((3, 3))  # R_ot
    r2 = reach_radius * reach_radius
    b0, b1, b2 = base[0], base[1], base[2]
    for n in range(N):
        w00, w01, w02, w03 = T_world_obj[n, 0, 0], T_world_obj[n, 0, 1], T_world_obj[n, 0, 2], T_world_obj[n, 0, 3]
        w10, w11, w12, w13 = T_world_obj[n, 1, 0], T_world_obj[n, 1, 1], T_world_obj[n, 1, 2], T_world_obj[n, 1, 3]
        w20, w21, w22, w23 = T_world_obj[n, 2, 0], T_world_obj[n, 2, 1], T_world_obj[n, 2, 2], T_world_obj[n, 2, 3]
        tx, ty, tz = T_world_tcp[n, 0, 3] - w03, T_world_tcp[n, 1, 3] - w13, T_world_tcp[n, 2, 3] - w23
        p0 = w00 * tx + w10 * ty + w20 * tz
        p1 = w01 * tx + w11 * ty + w21 * tz
        p2 = w02 * tx + w12 * ty + w22 * tz
        for i in range(3):
            for j in range(3):
                R[i, j] = (T_world_obj[n, 0, i] * T_world_tcp[n, 0, j] + T_world_obj[n, 1, i] * T_world_tcp[n, 1, j]
                           + T_world_obj[n, 2, i] * T_world_tcp[n, 2, j])
        c = cur[n]
        s0 = start[n]
        d_cur, f_cur = np.inf, False
        if 0 <= c < count[n]:
            d_cur, f_cur = _grasp_cost(P_og, s0 + c, w00, w01, w02, w03, w10, w11, w12, w13, w20, w21, w22, w23,
                                       p0, p1, p2, R, scores, score_weight, rot_weight, max_up_sin, min_tcp_z,
                                       min_palm_z, tcp_offset, b0, b1, b2, r2, np.inf)
        beat = d_cur - hysteresis  # a grasp must cost less than this to replace the current one
        best, d_best, f_best = -1, np.inf, False
        for g in range(count[n]):
            d, f = _grasp_cost(P_og, s0 + g, w00, w01, w02, w03, w10, w11, w12, w13, w20, w21, w22, w23,
                               p0, p1, p2, R, scores, score_weight, rot_weight, max_up_sin, min_tcp_z,
                               min_palm_z, tcp_offset, b0, b1, b2, r2, min(d_best, beat))
            if d < d_best:
                best, d_best, f_best = g, d, f
        if d_cur < np.inf and not d_best < beat:  # hysteresis: keep the current grasp
            idx_out[n], flip_out[n] = c, f_cur
        elif best >= 0:
            idx_out[n], flip_out[n] = best, f_best
    return idx_out, flip_out


def _select_object_frame(T_world_obj, T_world_tcp, T_obj_grasp, cur, cfg: GraspSelectionConfig, scores):
    return BatchedGraspSelector(T_obj_grasp, cfg, scores).select(T_world_obj, T_world_tcp, cur)


class BatchedGraspSelector:
    """:func:`select_grasp_targets` for one pool and config, with the constants prepared once.

    ``selector(T_world_obj (N, 4, 4), T_world_tcp (N, 4, 4), current_idx (N,))`` returns
    ``(idx (N,), T_obj_target (N, 4, 4))``; the simulator calls it every control step.

    :meth:`per_slot` builds one over several pools (one per object of a mixed batch): env slot ``s``
    chooses from pool ``slot_pool[s]``; pass the slots of the rows with ``rows=``.  Grasp indices are
    always indices into the env's own pool.
    """

    def __init__(self, T_obj_grasp: np.ndarray, cfg: GraspSelectionConfig | None = None,
                 scores: np.ndarray | None = None) -> None:
        cfg = cfg or GraspSelectionConfig()
        cfg.validate()
        self.T_obj_grasp = np.ascontiguousarray(_check_T("T_obj_grasp", T_obj_grasp))
        self._P_og = packed_grasps(self.T_obj_grasp)
        G = len(self.T_obj_grasp)
        use_scores = scores is not None and cfg.score_weight
        self._scores = np.asarray(scores, float).reshape(G) if use_scores else np.zeros(G)
        self._consts = (
            float(cfg.score_weight if use_scores else 0.0), cfg.rot_weight, cfg.hysteresis,
            float(np.sin(np.deg2rad(cfg.max_approach_up_deg))), cfg.table_height + cfg.min_tcp_height,
            cfg.table_height + cfg.min_palm_height, cfg.tcp_offset,
        )
        self._base = np.asarray(cfg.robot_base, float)
        self._reach = float(cfg.reach_radius)
        #: Per env slot (:meth:`per_slot`): first row of its pool in :attr:`T_obj_grasp` and its size.
        self.slot_start: np.ndarray | None = None
        self.slot_count: np.ndarray | None = None

    @classmethod
    def per_slot(cls, pools: list[np.ndarray], slot_pool: np.ndarray,
                 cfg: GraspSelectionConfig | None = None) -> "BatchedGraspSelector":
        """A selector over several pools (G_k, 4, 4) (object frames), concatenated: slot ``s`` uses
        ``pools[slot_pool[s]]``.  No scores (the env selects on distance only)."""
        counts = np.array([len(p) for p in pools], np.int64)
        sel = cls(np.concatenate([np.asarray(p, float).reshape(-1, 4, 4) for p in pools]), cfg)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        slot_pool = np.asarray(slot_pool, np.int64)
        sel.slot_start, sel.slot_count = starts[slot_pool], counts[slot_pool]
        return sel

    def _pools_of(self, rows, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(start (n,), count (n,)) int64 of the pools of slots ``rows`` (one pool: all of it)."""
        if self.slot_start is None:
            return np.zeros(n, np.int64), np.full(n, len(self.T_obj_grasp), np.int64)
        return np.ascontiguousarray(self.slot_start[rows]), np.ascontiguousarray(self.slot_count[rows])

    def select(self, T_world_obj: np.ndarray, T_world_tcp: np.ndarray, current_idx: np.ndarray,
               rows: np.ndarray | slice = slice(None)):
        """``(idx (N,), flip (N,))`` (see :func:`_select_kernel`) for env slots ``rows``."""
        return self._run(T_world_obj, T_world_tcp, current_idx, *self._pools_of(rows, len(T_world_obj)))

    def _run(self, T_world_obj, T_world_tcp, current_idx, start: np.ndarray, count: np.ndarray):
        return _select_kernel(
            np.ascontiguousarray(T_world_obj, float), np.ascontiguousarray(T_world_tcp, float), self._P_og, start, count, np.ascontiguousarray(current_idx, np.int64), self._scores, *self._consts,
            self._base, self._reach,
        )

    def __call__(self, T_world_obj: np.ndarray, T_world_tcp: np.ndarray, current_idx: np.ndarray,
                 rows: np.ndarray | slice = slice(None)):
        N = len(T_world_obj)
        if len(self.T_obj_grasp) == 0:
            return np.full(N, -1), np.broadcast_to(np.eye(4), (N, 4, 4)).copy()
        start, count = self._pools_of(rows, N)
        idx, flip = self._run(T_world_obj, T_world_tcp, current_idx, start, count)
        if self.slot_start is None:
            return idx, _flipped(self.T_obj_grasp, idx, flip)
        T = self.T_obj_grasp[start + np.clip(idx, 0, count - 1)]
        T[flip, :3, :2] *= -1.0  # FLIP_Z negates the x and y axes
        return idx, T


def _flipped(T_obj_grasp: np.ndarray, idx: np.ndarray, flip: np.ndarray) -> np.ndarray:
    """Pool grasps ``idx`` (N,) (clipped to the pool), right-multiplied by ``FLIP_Z`` where ``flip``."""
    T = T_obj_grasp[np.clip(idx, 0, len(T_obj_grasp) - 1)]
    T[flip, :3, :2] *= -1.0  # FLIP_Z negates the x and y axes
    return T


def select_grasp_targets(
    T_world_obj: np.ndarray,
    T_world_tcp: np.ndarray,
    T_obj_grasp: np.ndarray,
    current_idx: np.ndarray,
    cfg: GraspSelectionConfig | None = None,
    *,
    scores: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`select_grasps` with the targets in the object frame: ``(idx (N,), T_obj_target (N, 4, 4))``.

    ``T_obj_target`` is the selected pool grasp with the gripper flip resolved, so that
    ``T_world_obj @ T_obj_target`` is the flip-resolved world target; rows with ``idx = -1``
    hold pool grasp 0 unflipped (meaningless; check ``idx``).  The simulator's per-step call.
    """
    T_world_obj = _check_T("T_world_obj", T_world_obj)
    N = T_world_obj.shape[0]
    T_world_tcp = _check_T("T_world_tcp", T_world_tcp, (N,))
    cur = np.asarray(current_idx, int).reshape(-1)
    if cur.shape != (N,):
        raise ValueError(f"current_idx must have shape ({N},), got {np.shape(current_idx)}")
    return BatchedGraspSelector(T_obj_grasp, cfg, scores)(T_world_obj, T_world_tcp, cur)


class SelectBestGrasp:
    """Stateful single-environment grasp selection with hysteresis.

    Args:
        T_obj_grasp: (G, 4, 4) pool, e.g. ``ObjectSpec.T_obj_grasp``.
        cfg: selection parameters.
        scores: (G,) optional grasp scores.
    """

    def __init__(
        self,
        T_obj_grasp: np.ndarray,
        cfg: GraspSelectionConfig | None = None,
        scores: np.ndarray | None = None,
        reach_fn: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> None:
        self.T_obj_grasp = _check_T("T_obj_grasp", T_obj_grasp)
        self.cfg = cfg or GraspSelectionConfig()
        self.scores = scores
        self.reach_fn = reach_fn
        self.current = -1

    def reset(self) -> None:
        """Forget the current grasp (new episode)."""
        self.current = -1

    def __call__(self, T_world_obj: np.ndarray, T_world_tcp: np.ndarray) -> tuple[int, np.ndarray | None]:
        """Select for one step: (index, T_world_grasp (4, 4)) or (-1, None) when nothing is reachable."""
        idx, T = select_grasps(
            np.asarray(T_world_obj, float)[None], np.asarray(T_world_tcp, float)[None], self.T_obj_grasp,
            np.array([self.current]), self.cfg, scores=self.scores, reach_fn=self.reach_fn, return_pose=True,
        )
        self.current = int(idx[0])
        return (self.current, T[0]) if self.current >= 0 else (-1, None)
