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
) -> np.ndarray:
    """Assemble (N, 49) observations.

    Args:
        P_g, P_o, P_o_prev: (N, 4, 3) keypoints (m, world).
        q, qvel: (N, 6) joint positions (rad) and velocities (rad/s).
        gripper_closed: (N,) bool.
        q_lower, q_upper, qvel_limit: (6,) limits.
        out: optional preallocated (N, 49) float32 buffer.
    """
    n = q.shape[0]
    if out is None:
        out = np.empty((n, OBS_DIM), dtype=np.float32)
    out[:, 0:12] = P_g.reshape(n, 12)
    out[:, 12:24] = (P_g - P_o).reshape(n, 12)
    out[:, 24:36] = (P_o - P_o_prev).reshape(n, 12)
    out[:, 36:42] = 2.0 * (q - q_lower) / (q_upper - q_lower) - 1.0
    out[:, 42:48] = qvel / qvel_limit
    out[:, 48] = gripper_closed
    np.clip(out, -OBS_BOUND, OBS_BOUND, out=out)
    return out
