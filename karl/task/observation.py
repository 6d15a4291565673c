"""The controller's observation, shared by training, evaluation and ``karl run``.

Layout 1 (float32, 49 values; all positions in the world frame, metres)::

    index   symbol  meaning                                                unit
    0:12    P_g     gripper keypoints (2 fingertip centres, 2 palm points)  m
    12:24   E_g     P_g − P_o, error to the grasp keypoints                 m
    24:36   Δ_g     P_o − P_o', change of grasp keypoints since last step   m
    36:42   Q_p     joint positions normalised to [−1, 1] by joint limits   –
    42:48   Q_v     joint velocities / velocity limit                       –
    48      b       gripper state (1 closed, 0 open)                        –

``P_o`` are the same four keypoints placed at the selected grasp pose of the *estimated*
object pose (perception when visible, the EKF belief when lost).

Layout 2 (51 values, the default since the real-task milestone) appends the estimate's uncertainty,
so that a growing uncertainty can make the policy more conservative (KARL §IV-B)::

    49      σ_p     EKF 3σ position radius, clipped to [0, 1]               m
    50      τ       time since the last fresh perception pose / 3 s, ≤ 1    –

Policies record the layout they were trained with (``obs_layout`` in their metadata); layout 1 is
kept so the first milestone's policies still run.
"""

from __future__ import annotations

import numpy as np

from karl.geometry.jit import njit, njit_helper

OBS_TERMS: tuple[tuple[str, int], ...] = (
    ("P_g", 12),
    ("E_g", 12),
    ("Delta_g", 12),
    ("Q_p", 6),
    ("Q_v", 6),
    ("b", 1),
)
OBS_DIM = sum(n for _, n in OBS_TERMS)
#: Terms appended by layout 2.
OBS_TERMS_V2: tuple[tuple[str, int], ...] = (("sigma_p", 1), ("tau", 1))
#: The layout new policies are trained with.
OBS_LAYOUT = 2
#: τ's time scale (s).
LOST_TIME_SCALE = 3.0


def obs_dim(layout: int = OBS_LAYOUT) -> int:
    """Observation length of ``layout`` (1: 49, 2: 51)."""
    if layout == 1:
        return OBS_DIM
    if layout == 2:
        return OBS_DIM + sum(n for _, n in OBS_TERMS_V2)
    raise ValueError(f"unknown observation layout {layout} (known: 1, 2)")
#: Observations are clipped to ±OBS_BOUND (no physical value comes close; guards against NaN blow-ups).
OBS_BOUND = 10.0


def build_observation(
    P_g: np.ndarray,
    P_o: np.ndarray,
    P_o_prev: np.ndarray,
    q: np.ndarray,
    qvel: np.ndarray,
    gripper_closed: np.ndarray,
    q_lower: np.ndarray,
    q_upper: np.ndarray,
    qvel_limit: np.ndarray,
    out: np.ndarray | None = None,
    rows: np.ndarray | None = None,
    *,
    layout: int = 1,
    pos_sigma3: np.ndarray | None = None,
    lost_time: np.ndarray | None = None,
) -> np.ndarray:
    """Assemble (N, 49) observations (the layout above), clipped to ±:data:`OBS_BOUND`.

    Args:
        P_g, P_o, P_o_prev: (N, 4, 3) keypoints (m, world).
        q, qvel: (N, 6) joint positions (rad) and velocities (rad/s).
        gripper_closed: (N,) bool.
        q_lower, q_upper, qvel_limit: (6,) limits.
        out: optional preallocated (N, 49) float32 buffer.
        rows: write only these env rows of ``out`` (from the same rows of the inputs); all if None.
        layout: 1 or 2 (module docstring); layout 2 needs ``pos_sigma3`` (N,) m and ``lost_time`` (N,) s.
    """
    n = q.shape[0]
    if out is None:
        out = np.empty((n, obs_dim(layout)), dtype=np.float32)
    rows = np.arange(n) if rows is None else np.asarray(rows, dtype=np.int64).reshape(-1)
    _observation_rows(
        out, rows, np.ascontiguousarray(P_g, float), np.ascontiguousarray(P_o, float),
        np.ascontiguousarray(P_o_prev, float), np.ascontiguousarray(q, float), np.ascontiguousarray(qvel, float),
        np.ascontiguousarray(gripper_closed, np.bool_), np.asarray(q_lower, float), np.asarray(q_upper, float),
        np.asarray(qvel_limit, float), OBS_BOUND,
    )
    if layout == 2:
        if pos_sigma3 is None or lost_time is None:
            raise ValueError("observation layout 2 needs pos_sigma3 and lost_time")
        _uncertainty_rows(out, rows, np.ascontiguousarray(pos_sigma3, float), np.ascontiguousarray(lost_time, float),
                          OBS_DIM, LOST_TIME_SCALE)
    return out


@njit
def _uncertainty_rows(out, rows, pos_sigma3, lost_time, col, lost_scale):
    """Layout 2's two values: the EKF's 3σ radius (m; NaN or +inf → 1) and the time since the last fresh
    pose / ``lost_scale``, each clipped to [0, 1]."""
    for r in range(rows.shape[0]):
        e = rows[r]
        sig = pos_sigma3[e]
        if np.isnan(sig) or sig == np.inf:
            sig = 1.0
        out[e, col] = _clip01(sig)
        out[e, col + 1] = _clip01(lost_time[e] / lost_scale)


@njit_helper
def _clip01(v):
    """``np.clip(v, 0, 1)`` of one float (NaN stays NaN)."""
    if v < 0.0:
        return 0.0
    if v > 1.0:
        return 1.0
    return v


@njit
def _observation_rows(out, rows, P_g, P_o, P_o_prev, q, qvel, closed, q_lower, q_upper, qvel_limit, bound):
    for r in range(rows.shape[0]):
        e = rows[r]
        for m in range(4):
            for i in range(3):
                k = 3 * m + i
                out[e, k] = min(max(P_g[e, m, i], -bound), bound)
                out[e, 12 + k] = min(max(P_g[e, m, i] - P_o[e, m, i], -bound), bound)
                out[e, 24 + k] = min(max(P_o[e, m, i] - P_o_prev[e, m, i], -bound), bound)
        for j in range(6):
            x = 2.0 * (q[e, j] - q_lower[j]) / (q_upper[j] - q_lower[j]) - 1.0
            out[e, 36 + j] = min(max(x, -bound), bound)
            out[e, 42 + j] = min(max(qvel[e, j] / qvel_limit[j], -bound), bound)
        out[e, 48] = 1.0 if closed[e] else 0.0
