"""Step 256 batched eye-on-hand envs with random actions and print the outcome counts.

The env is an SB3 VecEnv: the same object PPO trains on.
"""

from collections import Counter

import numpy as np

from karl.task.config import load_env_config
from karl.task.vec_env import KarlVecEnv

if __name__ == "__main__":
    cfg = load_env_config().replace(motions={"linear": 0.5, "random": 0.5}, workspace="W_KARL")
    env = KarlVecEnv(256, cfg, seed=0)
    env.reset()
    rng = np.random.default_rng(0)
    outcomes: Counter[str] = Counter()
    for _ in range(200):
        _, _, dones, infos = env.step(rng.uniform(-1, 1, (256, 7)).astype(np.float32))
        outcomes.update(infos[i]["outcome"] for i in np.flatnonzero(dones))
    print(dict(outcomes))
    print("in view now:", env.sim.visible.mean(), "EKF 3-sigma radius (m):", env.sim.ekf.pos_sigma3.mean())
