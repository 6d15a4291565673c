"""Track a linearly moving object with the EKF through a 1 s blackout (no simulator needed)."""

import numpy as np

from karl.estimation import PoseEKF
from karl.geometry import make_T

if __name__ == "__main__":
    rng = np.random.default_rng(0)
    ekf = PoseEKF()
    v = np.array([0.05, 0.0, 0.0])  # 5 cm/s
    dt = 0.1
    for k in range(50):
        p_true = np.array([0.4, 0.0, 0.1]) + v * k * dt
        lost = 30 <= k < 40
        z = None if lost else make_T(p_true + rng.normal(0, 0.005, 3), np.array([1.0, 0, 0, 0]))
        if k:
            ekf.predict(dt)
        ekf.update(z)  # the first pose initialises the filter; None = object lost
        if k in (29, 39):
            err = np.linalg.norm(ekf.p_world_obj - p_true)
            print(f"t={k * dt:.1f}s lost={lost} error={100 * err:.2f} cm  3-sigma={100 * ekf.pos_sigma3:.2f} cm")
