"""``karl bench sim``: batched env throughput, PPO throughput ratio, memory, machine conditions.

* **Raw throughput**: random actions on ``KarlVecEnv`` (``config/env.toml``, kinematic judge,
  all per-step work included: arm limits, motion, FK, oracle perception + re-acquisition + EKF,
  grasp selection, MuJoCo collisions, grasp event, reward, auto-reset), in env-steps per second
  (one batch step = ``num_envs`` env-steps); with the collision worker process (the default for
  training) and without it.  ``repeats`` timed windows, alternating between the two set-ups;
  the median is the headline, min and max the spread.  Every step is timed (per-step
  percentiles), numba compiles inside a window are counted, and each window records the cores
  other processes kept busy meanwhile (:class:`MachineProbe`): on a shared 2-core machine that,
  not the simulator, decides most of the spread.
* **PPO ratio**: SB3 PPO's ``learn`` throughput on this env at the final curriculum stage's
  training set-up (``karl train``: its env, reward weights and PPO settings, kinematic judge,
  collision worker, one torch thread during rollouts), divided by PPO's throughput on a
  zero-cost VecEnv with the same spaces and the same hyper-parameters at its best (SB3's
  default threading or karl's, whichever is faster), measured in the same run, so the ratio
  says how much the simulator costs on top of PPO itself.  The zero-cost env replays a
  stream recorded from karl's env (same observations, rewards and episode ends, so PPO's
  own work is identical); the all-zeros toy env, on which PPO runs ~10 % faster because of
  the degenerate data, is reported too.
* **Memory**: resident set size increase for building the 1024-env batch, plus the
  collision worker's whole resident set.
* **Machine**: cores, CPU model, the clock /proc shows, and :func:`reference_ms`, a fixed
  single-thread workload timed before and after, to tell a slower machine from a slower sim.
"""

from __future__ import annotations

import gc
import os
import sys
import time
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from karl.task.config import EnvConfig, load_env_config
from karl.task.observation import OBS_LAYOUT
from karl.task.vec_env import ACTION_SPACE, KarlVecEnv, observation_space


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

    def __init__(self, num_envs: int, episode_len: int = 350, recording: dict | None = None,
                 obs_layout: int = OBS_LAYOUT) -> None:
        self.render_mode = None
        space = observation_space(recording["layout"] if recording is not None else obs_layout)
        super().__init__(num_envs, space, ACTION_SPACE)
        self._obs = np.zeros((num_envs, space.shape[0]), np.float32)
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


# ---------------------------------------------------------------- machine conditions
def _cpu_jiffies() -> tuple[int, int, int]:
    """(busy, total, steal) jiffies over all cores since boot, from /proc/stat."""
    try:
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
    except OSError:
        return 0, 0, 0
    total = sum(v[:8])
    return total - v[3] - v[4], total, v[7]


def _proc_jiffies(pid: int | str = "self") -> int:
    """utime + stime (jiffies) of one process, from /proc/<pid>/stat (0 if unreadable)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return int(fields[11]) + int(fields[12])
    except (OSError, IndexError, ValueError):
        return 0


class MachineProbe:
    """What else the machine did during a timed window: the cores other processes kept busy
    (all busy time on the machine minus this process's and ``pids``' own), the hypervisor's
    steal, and the 1-minute load average at the start.  Jiffy resolution (10 ms) limits it to
    windows of a second or more."""

    def __init__(self, pids: tuple[int, ...] = ()) -> None:
        self.pids = pids

    def __enter__(self) -> "MachineProbe":
        self.load1 = os.getloadavg()[0]
        self._own0 = _proc_jiffies() + sum(_proc_jiffies(p) for p in self.pids)
        self._busy0, self._total0, self._steal0 = _cpu_jiffies()
        return self

    def __exit__(self, *exc) -> None:
        busy, total, steal = _cpu_jiffies()
        own = _proc_jiffies() + sum(_proc_jiffies(p) for p in self.pids)
        cores = os.cpu_count() or 1
        span = max(total - self._total0, 1) / cores  # jiffies of wall time per core
        self.other_cores = max(0.0, (busy - self._busy0) - (own - self._own0)) / span
        self.steal_cores = (steal - self._steal0) / span

    def as_dict(self) -> dict[str, float]:
        return {"load1_at_start": round(self.load1, 2), "other_processes_cores": round(self.other_cores, 2),
                "steal_cores": round(self.steal_cores, 3)}


def reference_ms(reps: int = 3) -> float:
    """A fixed single-thread CPU workload (pure Python arithmetic + small numpy products, the
    mix of a control step), best of ``reps``, in ms: a yardstick for the machine's speed at
    the moment, to tell a slower machine from a slower simulator."""
    a = np.random.default_rng(0).normal(size=(64, 64))
    best = np.inf
    for _ in range(reps):
        t = time.perf_counter()
        x = 0.0
        for i in range(100_000):
            x += i * 1e-9
        for _ in range(300):
            a = np.tanh(a @ a.T * 1e-3)
        best = min(best, time.perf_counter() - t)
    return 1e3 * best


def machine_info() -> dict[str, Any]:
    """Cores, CPU model and nominal clock (a VM shows the host's, not its current turbo state)."""
    model, mhz = "", []
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name") and not model:
                    model = line.split(":", 1)[1].strip()
                elif line.startswith("cpu MHz"):
                    mhz.append(float(line.split(":", 1)[1]))
    except OSError:
        pass
    freq = None
    try:
        with open("/sys/devices/system/cpu/cpu0/cpufreq/scaling_cur_freq") as f:
            freq = int(f.read()) / 1e3
    except OSError:
        pass
    return {"cores": os.cpu_count(), "cpu_model": model, "cpuinfo_mhz": mhz,
            "cpufreq_mhz": freq, "reference_ms": reference_ms()}


def _numba_signatures() -> int:
    """Compiled signatures of every numba dispatcher in karl's loaded modules: if the count
    grows during a timed window, a kernel was compiled (or loaded from cache) inside it."""
    from numba.core.dispatcher import Dispatcher

    n = 0
    for name, mod in list(sys.modules.items()):
        if not name.startswith("karl") or mod is None:
            continue
        for v in list(vars(mod).values()):
            if isinstance(v, Dispatcher):
                n += len(v.signatures)
    return n


def spread(values: list[float]) -> dict[str, float]:
    """Median, min and max of repeated measurements."""
    v = np.asarray(values, float)
    return {"median": float(np.median(v)), "min": float(v.min()), "max": float(v.max())}


# ---------------------------------------------------------------- raw throughput
class RawRun:
    """One batched env under random actions, timed in windows of ``steps`` batch steps.

    The first :data:`WARMUP` steps (numba kernels loading from the on-disk cache or compiling,
    first-touch allocations, the collision worker's first pass) are timed apart, then one
    untimed window of ``steps`` runs before the timed ones (a kernel first used on a rarer event
    compiles there: ≈ 0.4 s per signature on a cold numba cache, enough to halve a 1 s window;
    ``compiled_kernels`` per window says if one still slipped in).  Every
    step is timed, so a stray slow step (a compile, a page fault, another process) shows in
    the per-step percentiles instead of hiding in the mean.  ``steps`` counts batch steps;
    one batch step is ``num_envs`` env-steps (auto-resets included, nothing counted twice).
    """

    WARMUP = 5

    def __init__(self, num_envs: int, steps: int, seed: int, worker: bool, cfg: EnvConfig | None = None) -> None:
        gc.collect()
        rss0 = rss_mib()
        t = time.perf_counter()
        self.env = KarlVecEnv(num_envs, (cfg or load_env_config()).replace(collision_worker=worker), seed=seed)
        self.build_s = time.perf_counter() - t
        self.rss_envs = rss_mib() - rss0
        self.num_envs, self.steps, self.worker = num_envs, steps, worker
        self._rng = np.random.default_rng(seed)
        self.env.reset()
        proc = self.env.sim._worker if worker else None
        self.worker_pid = proc.pid if proc is not None else None
        self._helped: list[int] = []
        if proc is not None:  # count the envs the main process computes itself (work sharing)
            help_ = proc.help

            def counted_help(*args):
                k = help_(*args)
                self._helped.append(k)
                return k

            proc.help = counted_help
        sig0 = _numba_signatures()
        t = time.perf_counter()
        for _ in range(self.WARMUP):
            self.env.step(self._actions())
        self.warmup_s = time.perf_counter() - t
        # then one untimed window: kernels first called on rarer events (the re-registration
        # model's sampler after the first losses) load or compile here, not in a timed window
        for _ in range(steps):
            self.env.step(self._actions())
        self.compiled_in_warmup = _numba_signatures() - sig0
        self.windows: list[dict[str, Any]] = []
        self.step_ms: list[float] = []

    def _actions(self) -> np.ndarray:
        return self._rng.uniform(-1, 1, (self.num_envs, 7)).astype(np.float32)

    def window(self) -> dict[str, Any]:
        actions = [self._actions() for _ in range(self.steps)]
        sig0 = _numba_signatures()
        self._helped.clear()
        per = np.zeros(self.steps)
        clock = time.perf_counter
        with MachineProbe((self.worker_pid,) if self.worker_pid else ()) as probe:
            t0 = clock()
            for k in range(self.steps):
                t = clock()
                self.env.step(actions[k])
                per[k] = clock() - t
            dt = clock() - t0
        self.step_ms += (1e3 * per).tolist()
        w = {"env_steps_per_s": self.num_envs * self.steps / dt, "ms_per_batch_step": 1e3 * dt / self.steps,
             "compiled_kernels": _numba_signatures() - sig0, **probe.as_dict()}
        if self._helped:  # share of the MuJoCo pass the main process did (the worker the rest)
            w["main_process_collision_share"] = float(np.mean(self._helped)) / self.num_envs
        self.windows.append(w)
        return w

    def summary(self) -> dict[str, Any]:
        rss_worker = rss_mib(self.worker_pid) if self.worker_pid else 0.0
        rates = [w["env_steps_per_s"] for w in self.windows]
        p = np.percentile(self.step_ms, (50, 90, 99, 100)) if self.step_ms else [np.nan] * 4
        return {
            "num_envs": self.num_envs, "steps": self.steps, "repeats": len(self.windows),
            "env_steps_per_s": float(np.median(rates)),
            "env_steps_per_s_spread": spread(rates),
            "ms_per_batch_step": float(np.median([w["ms_per_batch_step"] for w in self.windows])),
            "step_ms_percentiles": dict(zip(("p50", "p90", "p99", "max"), map(float, p))),
            "warmup_s": self.warmup_s, "compiled_kernels_in_warmup": self.compiled_in_warmup,
            "build_s": self.build_s,
            "rss_mib_for_envs": self.rss_envs + rss_worker, "rss_mib_worker": rss_worker,
            "rss_mib_total": rss_mib(),
            "collision_worker": self.worker, "windows": self.windows,
        }

    def close(self) -> None:
        self.env.close()


def bench_raw(num_envs: int = 1024, steps: int = 100, seed: int = 0, worker: bool = True,
              repeats: int = 1) -> dict[str, Any]:
    """Random-action throughput of one env set-up: median, min, max over ``repeats`` windows."""
    run = RawRun(num_envs, steps, seed, worker)
    try:
        for _ in range(repeats):
            run.window()
        return run.summary()
    finally:
        run.close()


def bench_raw_pair(num_envs: int = 1024, steps: int = 100, seed: int = 0, repeats: int = 3) -> dict[str, Any]:
    """With and without the collision worker, windows alternating so that a busy spell on the
    machine hits both set-ups alike (the memory figures come from building each in turn)."""
    runs = [RawRun(num_envs, steps, seed, worker=True)]
    try:
        runs.append(RawRun(num_envs, steps, seed, worker=False))
        for _ in range(repeats):
            for r in runs:
                r.window()
        return {"raw": runs[0].summary(), "raw_single_process": runs[1].summary()}
    finally:
        for r in runs:
            r.close()


# ---------------------------------------------------------------- PPO ratio
def training_setup(curriculum: str = "karl", stage: int | None = None, tail: int = 0):
    """``(env config, reward weights, PPO config, stage index)`` of a curriculum stage as ``karl train``
    builds it (default: the final stage), with the collision worker.  ``tail = 0``: the stage itself,
    with the kinematic judge; ``tail = k``: its k-th tail, with that tail's own judge."""
    from karl.control.curriculum import load_curriculum

    cur = load_curriculum(curriculum)
    st = cur.stages[-1] if stage is None else cur.stage(stage)
    part = st.tail_stage(tail) if tail else st
    cfg = part.env_config().replace(collision_worker=True)
    if not tail:
        cfg = cfg.replace(judge="kinematic")
    return cfg, part.reward, cur.ppo, st.index


def _ppo_rate(venv: VecEnv, ppo_cfg, n_steps: int, iterations: int, seed: int, phase_threads: bool,
              init: dict[str, Any] | None = None) -> float:
    """SB3 PPO ``learn`` steps/s after one warm-up iteration, with the curriculum's PPO settings;
    ``phase_threads``: with :class:`~karl.control.train.PhaseThreads` (one torch thread during
    rollouts), as ``karl train``; ``init``: a policy file's contents to start from, with its
    observation statistics in a ``VecNormalize`` wrapper, as a tail starts from a trained policy."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize
    from torch import nn

    from karl.control.train import PhaseThreads, _load_into

    threads = torch.get_num_threads()
    if init is not None:
        venv = VecNormalize(venv, norm_obs=True, norm_reward=True, clip_obs=10.0, gamma=ppo_cfg.gamma)
    arch = list(ppo_cfg.net_arch)
    model = PPO(
        "MlpPolicy", venv, n_steps=n_steps, batch_size=min(ppo_cfg.batch_size, n_steps * venv.num_envs),
        n_epochs=ppo_cfg.n_epochs, learning_rate=ppo_cfg.learning_rate, gamma=ppo_cfg.gamma,
        gae_lambda=ppo_cfg.gae_lambda, clip_range=ppo_cfg.clip_range, ent_coef=ppo_cfg.ent_coef,
        vf_coef=ppo_cfg.vf_coef, max_grad_norm=ppo_cfg.max_grad_norm,
        policy_kwargs=dict(net_arch=dict(pi=arch, vf=arch), activation_fn=nn.ELU,
                           log_std_init=ppo_cfg.log_std_init),
        device="cpu", seed=seed, verbose=0,
    )
    if init is not None:
        _load_into(model, venv, init, checkpoint=False)
    cb = (lambda: [PhaseThreads(train=threads)]) if phase_threads else (lambda: None)
    total = n_steps * venv.num_envs
    try:
        model.learn(total, callback=cb())  # warm-up iteration
        t = time.perf_counter()
        model.learn(total * iterations, reset_num_timesteps=False, callback=cb())
        return total * iterations / (time.perf_counter() - t)
    finally:
        torch.set_num_threads(threads)


def record_stream(num_envs: int, steps: int, seed: int, cfg: EnvConfig | None = None, reward_weights=None,
                  log_std: float = 0.0) -> dict:
    """What karl's env returns over ``steps`` steps under a freshly initialised PPO policy's
    action statistics (Gaussian, std ``exp(log_std)``, clipped): observations, rewards, dones, infos."""
    cfg = (cfg or load_env_config()).replace(collision_worker=True)
    env = KarlVecEnv(num_envs, cfg, reward_weights, seed=seed)
    rng = np.random.default_rng(seed)
    std = float(np.exp(log_std))
    try:
        rec: dict = {"layout": cfg.obs_layout, "reset_obs": env.reset(), "obs": [], "rewards": [], "dones": [],
                     "infos": []}
        for _ in range(steps):
            a = np.clip(rng.normal(0, std, (num_envs, 7)), -1, 1).astype(np.float32)
            obs, rew, done, infos = env.step(a)
            for key, v in zip(("obs", "rewards", "dones", "infos"), (obs, rew, done, infos)):
                rec[key].append(v)
    finally:
        env.close()
    for key in ("obs", "rewards", "dones"):
        rec[key] = np.stack(rec[key])
    return rec


def bench_ppo(num_envs: int | None = None, iterations: int = 3, seed: int = 0, repeats: int = 3,
              curriculum: str = "karl", stage: int | None = None, tail: int = 0,
              init_policy: "os.PathLike | str | None" = None) -> dict[str, Any]:
    """PPO steps/s on karl's env (as ``karl train`` runs the curriculum's final stage, kinematic
    judge; with ``tail = k`` its k-th tail, with that tail's judge) over PPO on zero-cost envs with the
    same spaces and PPO settings.

    Baselines, each at SB3's best here (timed with SB3's default threading and with karl's
    per-phase threads, the faster counts): ``replay`` — karl's own recorded stream replayed at
    zero cost (:class:`ZeroCostVecEnv` with a recording), the ratio the target is judged on;
    ``zeros`` — all-zero observations and fixed-length episodes, reported alongside.  The headline
    figure is the best of ``repeats`` runs (median, min, max in ``spread``); runs alternate, so a
    slow spell on the machine hits every side.  With the physics judge the result also gives the
    share of env-steps with a physics grasp session live and the kinematic judge's disagreement with
    physics on the closures PPO's policy made (``physics``).  ``init_policy``: start every PPO run
    (karl's and the baselines') from that policy file, as a tail starts from a trained policy, so the
    closures, and with them the physics sessions, are a trained policy's.
    """
    import torch

    from karl.control.policy import read_policy_file

    cfg, reward, ppo_cfg, stage_index = training_setup(curriculum, stage, tail)
    init = read_policy_file(init_policy) if init_policy is not None else None
    num_envs = int(num_envs or ppo_cfg.n_envs)
    n_steps = ppo_cfg.n_steps
    rec = record_stream(num_envs, n_steps * (iterations + 1), seed, cfg, reward, ppo_cfg.log_std_init)
    keys = ("zeros_sb3", "zeros_phase", "replay_sb3", "replay_phase", "karl")
    runs: dict[str, list[float]] = {k: [] for k in keys}
    other: dict[str, list[float]] = {k: [] for k in runs}  # cores other processes kept busy meanwhile
    closure_log: list[tuple] = []
    sessions = {"session_steps": 0, "env_steps": 0}

    def timed(key: str, venv: VecEnv, phase: bool, pids: tuple[int, ...] = ()) -> None:
        with MachineProbe(pids) as probe:
            runs[key].append(_ppo_rate(venv, ppo_cfg, n_steps, iterations, seed, phase, init))
        other[key].append(round(probe.other_cores, 2))

    for _ in range(repeats):
        for key, phase in (("zeros_sb3", False), ("zeros_phase", True)):
            timed(key, ZeroCostVecEnv(num_envs, obs_layout=cfg.obs_layout), phase)
        for key, phase in (("replay_sb3", False), ("replay_phase", True)):
            timed(key, ZeroCostVecEnv(num_envs, recording=rec), phase)
        env = KarlVecEnv(num_envs, cfg, reward, seed=seed)
        meter = None
        try:
            if env.sim.phys_judge is not None:
                from karl.bench.judge import _SessionMeter

                meter = _SessionMeter(env.sim.phys_judge, np.ones(num_envs, bool))
            worker = getattr(env.sim, "_worker", None)
            timed("karl", env, True, (worker.pid,) if worker is not None else ())
            if meter is not None:
                closure_log += env.sim.closure_log
                sessions["session_steps"] += meter.steps
                sessions["env_steps"] += n_steps * (iterations + 1) * num_envs  # warm-up + timed iterations
        finally:
            env.close()
    best = {k: max(v) for k, v in runs.items()}
    replay = max(best["replay_sb3"], best["replay_phase"])
    zeros = max(best["zeros_sb3"], best["zeros_phase"])
    # per repeat: karl over that repeat's best replay baseline
    ratios = [k / max(a, b) for k, a, b in zip(runs["karl"], runs["replay_sb3"], runs["replay_phase"])]
    out = {
        "setup": {"curriculum": curriculum, "stage": stage_index, **({"tail": tail} if tail else {}),
                  "judge": cfg.judge, "object": cfg.object,
                  "limit_profile": cfg.limit_profile, "control_hz": cfg.control_hz, "workspace": cfg.workspace,
                  "collision_worker": cfg.collision_worker},
        "num_envs": num_envs, "n_steps": n_steps, "batch_size": min(ppo_cfg.batch_size, n_steps * num_envs),
        "n_epochs": ppo_cfg.n_epochs, "torch_threads": torch.get_num_threads(), "repeats": repeats,
        "karl_steps_per_s": best["karl"],
        "replay_steps_per_s": replay, "zeros_steps_per_s": zeros,
        "ratio": best["karl"] / replay, "ratio_vs_zero_observations": best["karl"] / zeros,
        "spread": {"karl_steps_per_s": spread(runs["karl"]), "ratio_per_repeat": spread(ratios)},
        "dones_per_step": float(rec["dones"].sum(1).mean()),
        "all_runs": runs, "other_processes_cores": other,
    }
    if init_policy is not None:
        out["setup"]["init_policy"] = str(init_policy)
    if cfg.judge == "physics":
        from karl.bench.judge import agreement

        agree = agreement(closure_log)
        out["physics"] = {
            "env_steps_with_physics_session_pct": 100.0 * sessions["session_steps"] / max(sessions["env_steps"], 1),
            "closures_judged": agree["closures"], "disagreement_pct": agree["disagreement_pct"],
            "disagreement_ci95_pct": agree["disagreement_ci95_pct"], "confusion": agree["confusion"],
            "closures_by": "the init policy under PPO's sampling" if init_policy is not None else
                           "PPO's freshly initialised policy (near-random actions)",
        }
    return out


def final_stage_as_trained(parts: list[tuple[int, dict[str, Any]]]) -> dict[str, Any]:
    """The PPO ratio over the final stage's whole budget: ``parts`` are ``(env steps, bench_ppo result)``
    for the stage and each tail; wall time adds up per part, so the ratio is the replay's time over
    karl's for the same steps."""
    steps = sum(n for n, _ in parts)
    karl_s = sum(n / r["karl_steps_per_s"] for n, r in parts)
    replay_s = sum(n / r["replay_steps_per_s"] for n, r in parts)
    return {"env_steps": steps, "karl_steps_per_s": steps / karl_s, "replay_steps_per_s": steps / replay_s,
            "ratio": replay_s / karl_s,
            "parts": [{"env_steps": n, "judge": r["setup"]["judge"], "ratio": r["ratio"]} for n, r in parts]}


def _physics_tail_figures(main: dict[str, Any], seed: int, repeats: int) -> dict[str, Any]:
    """The PPO ratio at the final stage's physics-judged tail (when it has one) and over the stage's
    whole budget as trained (``main``: :func:`bench_ppo` at the stage itself; kinematic tails cost what
    the stage costs per step, they change reward weights only)."""
    from karl.control.curriculum import load_curriculum

    final = load_curriculum("karl").stages[-1]
    parts: list[tuple[int, dict[str, Any]]] = [(final.steps, main)]
    out: dict[str, Any] = {}
    for k, t in enumerate(final.tails, 1):
        cfg = final.tail_stage(k).env_config()
        if cfg.judge == "physics":
            # from the shipped KARL policy: the tail starts from a trained policy, whose closures (and
            # physics sessions) are what the tail's training pays for
            from karl.assets import policy_path

            out[f"ppo_tail{k}_physics"] = res = bench_ppo(seed=seed, repeats=repeats, tail=k,
                                                         init_policy=policy_path("karl"))
            parts.append((t.steps, res))
        else:
            parts.append((t.steps, main))
    if len(parts) > 1:
        out["ppo_final_stage_as_trained"] = final_stage_as_trained(parts)
    return out


def bench_sim(num_envs: int = 1024, steps: int = 100, ppo: bool = True, seed: int = 0, repeats: int = 3,
              ppo_1024: bool = False, physics_tail: bool = True) -> dict[str, Any]:
    """All sim figures in one run (JSON-able dict): raw throughput with and without the collision
    worker (``repeats`` alternating windows: median, min, max), the machine's conditions, the PPO
    ratio at the final stage's training set-up (and at 1024 envs), and, with ``physics_tail``, at its
    physics-judged tail (share of env-steps in physics, judge disagreement) and over the stage's whole
    budget as trained."""
    out: dict[str, Any] = {"machine": machine_info()}
    out.update(bench_raw_pair(num_envs, steps, seed, repeats))
    out["targets"] = {"env_steps_per_s": 100_000, "ppo_ratio": 0.7, "rss_mib_for_1024_envs": 2048}
    if ppo:
        out["ppo"] = bench_ppo(seed=seed, repeats=repeats)  # the training set-up: 256 envs x 64 steps
        if physics_tail:
            out.update(_physics_tail_figures(out["ppo"], seed, repeats))
        if ppo_1024:
            out["ppo_1024_envs"] = bench_ppo(num_envs=1024, iterations=2, seed=seed, repeats=max(1, repeats - 1))
    out["machine"]["reference_ms_after"] = reference_ms()
    return out
