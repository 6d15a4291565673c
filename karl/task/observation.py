"""The controller's observation, shared by training, evaluation and ``karl run``.

Layout (float32, 49 values; all positions in the world frame, metres)::

    index   symbol  meaning                                                unit
    0:12    P_g     gripper keypoints (2 fingertip centres, 2 palm points)  m
    12:24   E_g     P_g − P_o, error to the grasp keypoints                 m
    24:36   Δ_g     P_o − P_o', change of grasp keypoints since last step   m
    36:42   Q_p     joint positions normalised to [−1, 1] by joint limits   –
    42:48   Q_v     joint velocities / velocity limit                       –
    48      b       gripper state (1 closed, 0 open)                        –

``P_o`` are the same four keypoints placed at the selected grasp pose of the *estimated*
object pose (perception when visible, the EKF belief when lost).
"""

from __future__ import annotations

import numpy as np

from karl.geometry.jit import njit

OBS_TERMS: tuple[tuple[str, int], ...] = (
    ("P_g", 12),
    ("E_g", 12),
    ("Delta_g", 12),
    ("Q_p", 6),
    ("Q_v", 6),
    ("b", 1),
)
OBS_DIM = sum(n for _, n in OBS_TERMS)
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
) -> np.ndarray:
    """Assemble (N, 49) observations (the layout above), clipped to ±:data:`OBS_BOUND`.

    Args:
        P_g, P_o, P_o_prev: (N, 4, 3) keypoints (m, world).
        q, qvel: (N, 6) joint positions (rad) and velocities (rad/s).
        gripper_closed: (N,) bool.
        q_lower, q_upper, qvel_limit: (6,) limits.
        out: optional preallocated (N, 49) float32 buffer.
        rows: write only these env rows of ``out`` (from the same rows of the inputs); all if None.
    """
    n = q.shape[0]
    if out is None:
        out = np.empty((n, OBS_DIM), dtype=np.float32)
    rows = np.arange(n) if rows is None else np.asarray(rows, dtype=np.int64).reshape(-1)
    _observation_rows(
        out, rows, np.ascontiguousarray(P_g, float), np.ascontiguousarray(P_o, float),
        np.ascontiguousarray(P_o_prev, float), np.ascontiguousarray(q, float), np.ascontiguousarray(qvel, float),
        np.ascontiguousarray(gripper_closed, np.bool_), np.asarray(q_lower, float), np.asarray(q_upper, float),
        np.asarray(qvel_limit, float), OBS_BOUND,
    )
    return out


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
