"""``karl bench sim``: batched env throughput, PPO throughput ratio, memory.

* **Raw throughput**: random actions on ``KarlVecEnv`` (kinematic mode, all per-step work
  included: motion, FK, visibility, oracle perception + EKF, grasp selection, MuJoCo
  collisions, reward, auto-reset), in env-steps per second; with the collision worker
  process (the default for training) and without it.
* **PPO ratio**: SB3 PPO's ``learn`` throughput on this env, run as ``karl train`` runs it
  (collision worker, one torch thread during rollouts), divided by PPO's throughput on a
  zero-cost VecEnv with the same spaces and the same hyper-parameters at its best (SB3's
  default threading or karl's, whichever is faster), measured in the same run, so the ratio
  says how much the simulator costs on top of PPO itself.  The zero-cost env replays a
  stream recorded from karl's env (same observations, rewards and episode ends, so PPO's
  own work is identical); the all-zeros toy env, on which PPO runs ~10 % faster because of
  the degenerate data, is reported too.
* **Memory**: resident set size increase for building the 1024-env batch, plus the
  collision worker's whole resident set.
"""

from __future__ import annotations

import gc
import time
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from karl.task.config import load_env_config
from karl.task.vec_env import ACTION_SPACE, OBSERVATION_SPACE, KarlVecEnv


def rss_mib(pid: int | str = "self") -> float:
    """Resident set size (MiB) of a process (this one by default), from /proc."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class ZeroCostVecEnv(VecEnv):
    """A VecEnv with karl's spaces whose step costs nothing.

    Default: all-zero observations and fixed-length episodes (every env truncates after
    ``episode_len`` steps).  With ``recording`` (from :func:`record_stream`) it replays a
    stream recorded from karl's env instead: the same observations, rewards, episode ends and
    infos, step for step, so PPO does exactly the work it does on karl's env, minus the
    simulation.  (PPO itself runs measurably faster on all-zero observations than on real
    ones, so the replay isolates the simulator's cost; both baselines are reported.)
    """

    def __init__(self, num_envs: int, episode_len: int = 350, recording: dict | None = None) -> None:
        self.render_mode = None
        super().__init__(num_envs, OBSERVATION_SPACE, ACTION_SPACE)
        self._obs = np.zeros((num_envs, OBSERVATION_SPACE.shape[0]), np.float32)
        self._t = np.zeros(num_envs, int)
        self._len = episode_len
        self._rec = recording
        self._k = 0
        if recording is not None and recording["obs"].shape[1] != num_envs:
            raise ValueError(f"recording has {recording['obs'].shape[1]} envs, not {num_envs}")

    def reset(self):
        self._t[:] = 0
        self._k = 0
        return self._obs.copy() if self._rec is None else self._rec["reset_obs"].copy()

    def step_async(self, actions):
        pass

    def step_wait(self):
        if self._rec is not None:
            rec, k = self._rec, self._k % len(self._rec["obs"])
            self._k += 1
            return rec["obs"][k].copy(), rec["rewards"][k].copy(), rec["dones"][k].copy(), list(rec["infos"][k])
        self._t += 1
        done = self._t >= self._len
        infos = [{} for _ in range(self.num_envs)]
        for i in np.flatnonzero(done):
            infos[i] = {"terminal_observation": self._obs[i], "TimeLimit.truncated": True}
        self._t[done] = 0
        return self._obs.copy(), np.zeros(self.num_envs, np.float32), done, infos

    def close(self):
        pass

    def get_attr(self, attr_name, indices=None):
        return [None] * self.num_envs

    def set_attr(self, attr_name, value, indices=None):
        pass

    def env_method(self, method_name, *args, indices=None, **kwargs):
        return [None] * self.num_envs

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * self.num_envs


def bench_raw(num_envs: int = 1024, steps: int = 100, seed: int = 0, worker: bool = True) -> dict[str, float]:
    gc.collect()
    rss0 = rss_mib()
    env = KarlVecEnv(num_envs, load_env_config().replace(collision_worker=worker), seed=seed)
    rss1 = rss_mib()
    rng = np.random.default_rng(seed)
    env.reset()
    actions = rng.uniform(-1, 1, (steps + 5, num_envs, 7)).astype(np.float32)
    for k in range(5):
        env.step(actions[k])
    t = time.perf_counter()
    for k in range(steps):
        env.step(actions[5 + k])
    dt = time.perf_counter() - t
    proc = env.sim._worker
    rss_worker = rss_mib(proc.pid) if proc is not None else 0.0
    out = {
        "num_envs": num_envs,
        "steps": steps,
        "env_steps_per_s": num_envs * steps / dt,
        "ms_per_batch_step": 1e3 * dt / steps,
        "rss_mib_for_envs": rss1 - rss0 + rss_worker,
        "rss_mib_worker": rss_worker,
        "rss_mib_total": rss_mib(),
        "collision_worker": worker,
    }
    env.close()
    return out


def _ppo_rate(venv: VecEnv, n_steps: int, batch_size: int, iterations: int, seed: int, phase_threads: bool) -> float:
    """SB3 PPO ``learn`` steps/s after one warm-up iteration; ``phase_threads``: with
    :class:`~karl.control.train.PhaseThreads` (one torch thread during rollouts), as ``karl train``."""
    import torch
    from stable_baselines3 import PPO
    from torch import nn

    from karl.control.train import PhaseThreads

    threads = torch.get_num_threads()
    model = PPO(
        "MlpPolicy", venv, n_steps=n_steps, batch_size=batch_size, n_epochs=5, learning_rate=3e-4,
        policy_kwargs=dict(net_arch=dict(pi=[256, 128, 64], vf=[256, 128, 64]), activation_fn=nn.ELU),
        device="cpu", seed=seed, verbose=0,
    )
    cb = (lambda: [PhaseThreads(train=threads)]) if phase_threads else (lambda: None)
    total = n_steps * venv.num_envs
    try:
        model.learn(total, callback=cb())  # warm-up iteration
        t = time.perf_counter()
        model.learn(total * iterations, reset_num_timesteps=False, callback=cb())
        return total * iterations / (time.perf_counter() - t)
    finally:
        torch.set_num_threads(threads)


def record_stream(num_envs: int, steps: int, seed: int) -> dict:
    """What karl's env returns over ``steps`` steps under a freshly initialised PPO policy's
    action statistics (Gaussian, std 1, clipped): observations, rewards, dones, infos."""
    env = KarlVecEnv(num_envs, load_env_config().replace(collision_worker=True), seed=seed)
    rng = np.random.default_rng(seed)
    try:
        rec: dict = {"reset_obs": env.reset(), "obs": [], "rewards": [], "dones": [], "infos": []}
        for _ in range(steps):
            obs, rew, done, infos = env.step(np.clip(rng.normal(0, 1, (num_envs, 7)), -1, 1).astype(np.float32))
            for key, v in zip(("obs", "rewards", "dones", "infos"), (obs, rew, done, infos)):
                rec[key].append(v)
    finally:
        env.close()
    for key in ("obs", "rewards", "dones"):
        rec[key] = np.stack(rec[key])
    return rec


def bench_ppo(num_envs: int = 256, n_steps: int = 64, batch_size: int = 4096, iterations: int = 3, seed: int = 0,
              repeats: int = 3):
    """PPO steps/s on karl's env (as ``karl train`` runs it) over PPO on zero-cost envs.

    Baselines, each at SB3's best here (timed with SB3's default threading and with karl's
    per-phase threads, the faster counts): ``replay`` — karl's own recorded stream replayed at
    zero cost (:class:`ZeroCostVecEnv` with a recording), the ratio the target is judged on;
    ``zeros`` — all-zero observations and fixed-length episodes, reported alongside.  Each
    figure is the best of ``repeats`` runs; runs alternate, so a slow spell on the machine hits
    every side.
    """
    import torch

    rec = record_stream(num_envs, n_steps * (iterations + 1), seed)
    runs: dict[str, list[float]] = {k: [] for k in ("zeros_sb3", "zeros_phase", "replay_sb3", "replay_phase", "karl")}
    for _ in range(repeats):
        for key, phase in (("zeros_sb3", False), ("zeros_phase", True)):
            runs[key].append(_ppo_rate(ZeroCostVecEnv(num_envs), n_steps, batch_size, iterations, seed, phase))
        for key, phase in (("replay_sb3", False), ("replay_phase", True)):
            venv = ZeroCostVecEnv(num_envs, recording=rec)
            runs[key].append(_ppo_rate(venv, n_steps, batch_size, iterations, seed, phase))
        env = KarlVecEnv(num_envs, load_env_config().replace(collision_worker=True), seed=seed)
        try:
            runs["karl"].append(_ppo_rate(env, n_steps, batch_size, iterations, seed, True))
        finally:
            env.close()
    best = {k: max(v) for k, v in runs.items()}
    replay = max(best["replay_sb3"], best["replay_phase"])
    zeros = max(best["zeros_sb3"], best["zeros_phase"])
    return {
        "num_envs": num_envs, "n_steps": n_steps, "batch_size": batch_size, "n_epochs": 5,
        "torch_threads": torch.get_num_threads(), "repeats": repeats,
        "karl_steps_per_s": best["karl"],
        "replay_steps_per_s": replay, "zeros_steps_per_s": zeros,
        "ratio": best["karl"] / replay, "ratio_vs_zero_observations": best["karl"] / zeros,
        "dones_per_step": float(rec["dones"].sum(1).mean()),
        "all_runs": runs,
    }


def bench_sim(num_envs: int = 1024, steps: int = 100, ppo: bool = True, seed: int = 0) -> dict[str, Any]:
    """All sim figures of the foundation issue in one run (JSON-able dict)."""
    out: dict[str, Any] = {
        "raw": bench_raw(num_envs, steps, seed, worker=True),
        "raw_single_process": bench_raw(num_envs, steps, seed, worker=False),
    }
    out["targets"] = {"env_steps_per_s": 100_000, "ppo_ratio": 0.7, "rss_mib_for_1024_envs": 2048}
    if ppo:
        out["ppo"] = bench_ppo(seed=seed)  # the training set-up: 256 envs x 64 steps
        out["ppo_1024_envs"] = bench_ppo(num_envs=1024, iterations=2, seed=seed, repeats=2)
    return out
