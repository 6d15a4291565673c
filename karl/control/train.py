"""Curriculum training with SB3 PPO on the batched MuJoCo env, top to bottom.

``train_stages(curriculum, stages, ...)`` runs the given stages in order; each stage starts
from the previous stage's policy (``<out>/stage<N-1>/policy.pt``).  Per stage:

1. seed numpy/torch, build ``KarlVecEnv`` with the stage's env overrides and reward weights,
   wrap in ``VecNormalize`` (observations and rewards);
2. build PPO (``device="cpu"``) from the curriculum's ``[ppo]`` table; load the previous
   stage's weights and observation statistics, or a checkpoint when resuming;
3. ``learn`` with :class:`StageCallback`: logs success/outcome rates and each reward term
   (tensorboard ``reward/<term>``), checkpoints every ``checkpoint_every`` steps and on
   Ctrl-C, and stops once the promotion rule holds (rolling success over ``window``
   episodes ≥ ``promote_success`` after ``min_steps``) or the step budget is spent;
4. write ``policy.pt`` (plain weights) and ``summary.json`` (steps, wall time, rates).

A stage with tails (:class:`karl.control.curriculum.TailConfig`) trains them next, each from the
policy of the part before it, in ``<out>/stage<N>/tail/``, ``<out>/stage<N>/tail2/``, … (same files);
:func:`final_policy` is then the last one's policy.
"""

from __future__ import annotations

import json
import logging
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.vec_env import VecNormalize
from torch import nn

from karl.control.curriculum import Curriculum, StageConfig
from karl.control.policy import ACT_DIM, read_policy_file, save_policy_file
from karl.control.provenance import collect_provenance
from karl.task.rewards import TERM_NAMES
from karl.errors import KarlError
from karl.task.vec_env import KarlVecEnv

log = logging.getLogger(__name__)

POLICY_FILE = "policy.pt"
CHECKPOINT_FILE = "checkpoint.pt"
SUMMARY_FILE = "summary.json"


class TrainingInterrupted(KarlError):
    """Ctrl-C during training; a checkpoint was written."""


@dataclass
class StageProgress:
    """What the progress display shows (updated by the callback)."""

    stage: int
    steps: int
    total: int
    steps_per_s: float
    success_rate: float
    episodes: int
    mean_ep_len: float
    terms: dict[str, float]


def stage_dir(out: Path, stage: int, tail: int = 0) -> Path:
    """``<out>/stage<N>``; for the stage's ``tail``-th tail ``<out>/stage<N>/tail`` (the first) or
    ``<out>/stage<N>/tail<k>`` (the k-th, k ≥ 2).  ``tail=True`` is the first tail."""
    d = Path(out) / f"stage{stage}"
    k = int(tail)
    return d if k == 0 else d / ("tail" if k == 1 else f"tail{k}")


def finished(part_dir: Path) -> bool:
    """Whether a stage's or tail's folder holds its summary and final policy."""
    return (part_dir / SUMMARY_FILE).is_file() and (part_dir / POLICY_FILE).is_file()


def final_policy(out: Path, stage: int) -> Path:
    """The policy a run's stage ``stage`` ended with: its last finished tail's (tails finish in order, and a
    part's summary is written after its policy), else the stage's own ``policy.pt``.  Tails are followed by
    their summaries, so an archive of the run that keeps only the final part's policy
    (``scripts/archive_runs.sh``) names the same file."""
    k = 0
    while (stage_dir(out, stage, k + 1) / SUMMARY_FILE).is_file():
        k += 1
    return stage_dir(out, stage, k) / POLICY_FILE


def _policy_payload(model: PPO, venv: VecNormalize, ppo_cfg, meta: dict, *, checkpoint: bool) -> dict[str, Any]:
    rms = venv.obs_rms
    data: dict[str, Any] = {
        "net_arch": list(ppo_cfg.net_arch),
        "log_std_init": float(ppo_cfg.log_std_init),
        "obs_dim": int(venv.observation_space.shape[0]),
        "act_dim": ACT_DIM,
        "policy_state": {k: v.detach().clone() for k, v in model.policy.state_dict().items()},
        "obs_mean": torch.as_tensor(rms.mean),
        "obs_var": torch.as_tensor(rms.var),
        "obs_count": float(rms.count),
        "clip_obs": float(venv.clip_obs),
        "epsilon": float(venv.epsilon),
        "meta": meta,
    }
    if checkpoint:
        data["optimizer_state"] = model.policy.optimizer.state_dict()
        data["num_timesteps"] = int(model.num_timesteps)
        data["ret_mean"] = float(np.asarray(venv.ret_rms.mean))
        data["ret_var"] = float(np.asarray(venv.ret_rms.var))
        data["ret_count"] = float(venv.ret_rms.count)
    return data


def _load_into(model: PPO, venv: VecNormalize, data: dict[str, Any], *, checkpoint: bool) -> None:
    model.policy.load_state_dict(data["policy_state"])
    rms = RunningMeanStd(shape=venv.observation_space.shape)
    rms.mean = np.asarray(data["obs_mean"], np.float64)
    rms.var = np.asarray(data["obs_var"], np.float64)
    rms.count = float(data.get("obs_count", 1e4))
    venv.obs_rms = rms
    if checkpoint:
        model.policy.optimizer.load_state_dict(data["optimizer_state"])
        model.num_timesteps = int(data["num_timesteps"])
        venv.ret_rms.mean = np.float64(data["ret_mean"])
        venv.ret_rms.var = np.float64(data["ret_var"])
        venv.ret_rms.count = float(data["ret_count"])


class StageCallback(BaseCallback):
    """Episode statistics, reward-term logging, checkpoints and stage promotion."""

    def __init__(
        self,
        stage: StageConfig,
        budget: int,
        save: Callable[[bool], None],
        checkpoint_every: int,
        on_progress: Callable[[StageProgress], None] | None,
    ) -> None:
        super().__init__()
        self.stage = stage
        self.budget = budget
        self.save = save
        self.checkpoint_every = checkpoint_every
        self.on_progress = on_progress
        self.outcomes: deque[bool] = deque(maxlen=stage.window)
        self.lengths: deque[int] = deque(maxlen=200)
        self.term_sums: dict[str, deque[float]] = {k: deque(maxlen=500) for k in TERM_NAMES}
        self.counts: dict[str, int] = {}
        self.episodes = 0
        self.promoted = False
        self._last_ckpt = 0
        self._t0 = time.perf_counter()
        self._steps0 = 0

    def _on_training_start(self) -> None:
        self._steps0 = self.num_timesteps
        self._last_ckpt = self.num_timesteps
        self._t0 = time.perf_counter()

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            if "outcome" in info:
                self.episodes += 1
                self.outcomes.append(info["is_success"])
                self.lengths.append(info["episode"]["l"])
                self.counts[info["outcome"]] = self.counts.get(info["outcome"], 0) + 1
                for k, v in info["reward_terms"].items():
                    self.term_sums[k].append(v)
        if self.num_timesteps - self._last_ckpt >= self.checkpoint_every:
            self.save(True)
            self._last_ckpt = self.num_timesteps
        rate = self.success_rate
        if (
            self.num_timesteps >= self.stage.min_steps
            and len(self.outcomes) >= self.stage.window
            and rate >= self.stage.promote_success
        ):
            self.promoted = True
            return False
        return self.num_timesteps < self.budget

    @property
    def success_rate(self) -> float:
        return float(np.mean(self.outcomes)) if self.outcomes else 0.0

    def _on_rollout_end(self) -> None:
        terms = {k: float(np.mean(v)) if v else 0.0 for k, v in self.term_sums.items()}
        for k, v in terms.items():
            self.logger.record(f"reward/{k}", v)
        self.logger.record("curriculum/stage", self.stage.index)
        self.logger.record("curriculum/success_rate", self.success_rate)
        total = max(1, sum(self.counts.values()))
        for k, v in self.counts.items():
            self.logger.record(f"outcome/{k}", v / total)
        sps = (self.num_timesteps - self._steps0) / max(1e-9, time.perf_counter() - self._t0)
        if self.on_progress:
            self.on_progress(
                StageProgress(
                    self.stage.index, self.num_timesteps, self.budget, sps, self.success_rate, self.episodes,
                    float(np.mean(self.lengths)) if self.lengths else 0.0, terms,
                )
            )


class PhaseThreads(BaseCallback):
    """Torch intra-op threads per PPO phase: ``rollout`` threads while collecting, ``train`` while updating.

    During rollouts the policy runs on one small batch per step, which one thread does as fast,
    and the second core belongs to the simulator's collision worker: a second torch (OpenMP)
    thread would spin on it after every forward pass.  The update phase has no simulator work
    and large minibatches, so it gets every core.  ``train = None``: the thread count torch had
    when training started.
    """

    def __init__(self, rollout: int = 1, train: int | None = None) -> None:
        super().__init__()
        self.rollout_threads = rollout
        self.train_threads = train

    def _on_training_start(self) -> None:
        if self.train_threads is None:
            self.train_threads = torch.get_num_threads()

    def _on_rollout_start(self) -> None:
        torch.set_num_threads(self.rollout_threads)

    def _on_rollout_end(self) -> None:
        torch.set_num_threads(self.train_threads or 1)

    def _on_training_end(self) -> None:
        torch.set_num_threads(self.train_threads or 1)

    def _on_step(self) -> bool:
        return True


def _seed_everything(seed: int) -> None:
    np.random.seed(seed)
    torch.manual_seed(seed)


def train_stage(
    curriculum: Curriculum,
    stage_index: int,
    out: Path,
    *,
    steps: int | None = None,
    n_envs: int | None = None,
    seed: int = 0,
    resume: bool = False,
    init_policy: Path | None = None,
    checkpoint_every: int = 500_000,
    on_progress: Callable[[StageProgress], None] | None = None,
    tensorboard: bool = True,
    tail: int = 0,
) -> dict[str, Any]:
    """Train one curriculum stage (with ``tail = k ≥ 1``: its k-th tail, from the policy of the part
    before it; ``True`` is the first); returns the summary (also written to ``summary.json``)."""
    tail = int(tail)
    stage = curriculum.stage(stage_index).tail_stage(tail) if tail else curriculum.stage(stage_index)
    ppo_cfg = curriculum.ppo
    sdir = stage_dir(out, stage_index, tail)
    budget = int(steps if steps is not None else stage.steps)
    n_envs = int(n_envs or ppo_cfg.n_envs)
    if budget <= 0 or n_envs <= 0:
        raise KarlError(f"--steps and --envs must be positive (got {budget}, {n_envs})")
    ckpt_path = sdir / CHECKPOINT_FILE
    if resume and not ckpt_path.is_file():
        raise KarlError(f"nothing to resume: {ckpt_path} does not exist (start without --resume)")
    if init_policy is None and tail and not resume:
        init_policy = stage_dir(out, stage_index, tail - 1) / POLICY_FILE
        if not init_policy.is_file():
            before = "the stage's policy" if tail == 1 else f"tail {tail - 1}'s policy"
            raise KarlError(
                f"stage {stage_index}'s tail {tail} starts from {before}, but {init_policy} is missing; "
                f"run `karl train --stage {stage_index} --curriculum {curriculum.name} --out {out} --resume` first"
            )
    elif init_policy is None and stage_index > 0 and not resume:
        prev = final_policy(out, stage_index - 1)
        if not prev.is_file():
            raise KarlError(
                f"stage {stage_index} starts from stage {stage_index - 1}'s policy, but {prev} is missing; "
                f"run `karl train --stage {stage_index - 1} --curriculum {curriculum.name} --out {out}` first"
            )
        init_policy = prev
    offset = 500 * tail  # each tail's own random streams
    _seed_everything(seed + stage_index + offset)
    # the collision worker overlaps MuJoCo with the rest of the step (same results, faster)
    env_cfg = stage.env_config().replace(collision_worker=n_envs >= 64)
    env = KarlVecEnv(n_envs, env_cfg, stage.reward, seed=seed + 1000 * stage_index + offset)
    venv = VecNormalize(env, norm_obs=True, norm_reward=True, clip_obs=10.0, gamma=ppo_cfg.gamma)
    n_steps = ppo_cfg.n_steps
    batch = min(ppo_cfg.batch_size, n_steps * n_envs)
    model = PPO(
        "MlpPolicy", venv, learning_rate=ppo_cfg.learning_rate, n_steps=n_steps, batch_size=batch,
        n_epochs=ppo_cfg.n_epochs, gamma=ppo_cfg.gamma, gae_lambda=ppo_cfg.gae_lambda,
        clip_range=ppo_cfg.clip_range, ent_coef=ppo_cfg.ent_coef, vf_coef=ppo_cfg.vf_coef,
        max_grad_norm=ppo_cfg.max_grad_norm,
        policy_kwargs=dict(net_arch=dict(pi=list(ppo_cfg.net_arch), vf=list(ppo_cfg.net_arch)),
                           activation_fn=nn.ELU, log_std_init=ppo_cfg.log_std_init),
        tensorboard_log=str(sdir / "tb") if tensorboard else None, device="cpu", seed=seed + stage_index + offset,
        verbose=0,
    )
    if resume:
        _load_into(model, venv, read_policy_file(ckpt_path), checkpoint=True)
    elif init_policy is not None:
        _load_into(model, venv, read_policy_file(init_policy), checkpoint=False)
    t0 = time.perf_counter()
    prior_wall = 0.0
    if resume and (sdir / "wall.json").is_file():
        prior_wall = float(json.loads((sdir / "wall.json").read_text())["wall_s"])
    meta = {
        "curriculum": curriculum.name, "stage": stage_index, "seed": seed, "n_envs": n_envs,
        "init_policy": str(init_policy) if init_policy else "", **({"tail": tail} if tail else {}),
        # code version, config hashes, observation layout and library versions (karl.control.provenance)
        "provenance": collect_provenance(curriculum.name, env_cfg.obs_layout),
    }

    def save(checkpoint: bool) -> None:
        wall = prior_wall + time.perf_counter() - t0
        m = {**meta, "steps": int(model.num_timesteps), "wall_s": wall}
        save_policy_file(ckpt_path, _policy_payload(model, venv, ppo_cfg, m, checkpoint=True))
        (sdir / "wall.json").write_text(json.dumps({"wall_s": wall}))
        if not checkpoint:
            save_policy_file(sdir / POLICY_FILE, _policy_payload(model, venv, ppo_cfg, m, checkpoint=False))

    cb = StageCallback(stage, budget, save, checkpoint_every, on_progress)
    remaining = max(0, budget - model.num_timesteps)
    try:
        model.learn(total_timesteps=remaining, callback=[PhaseThreads(), cb], reset_num_timesteps=not resume,
                    progress_bar=False)
    except KeyboardInterrupt:
        save(True)
        raise TrainingInterrupted(
            f"interrupted at {model.num_timesteps} steps{f' of tail {tail}' if tail else ''}; checkpoint saved to "
            f"{ckpt_path}; continue with `karl train --stage {stage_index} --curriculum {curriculum.name} --out {out} "
            f"--resume`"
        ) from None
    save(False)
    env.close()
    summary = {
        **meta, "steps": int(model.num_timesteps), "wall_s": prior_wall + time.perf_counter() - t0,
        "promoted": cb.promoted, "success_rate": cb.success_rate, "episodes": cb.episodes,
        "outcomes": cb.counts, "reward_terms": {k: float(np.mean(v)) if v else 0.0 for k, v in cb.term_sums.items()},
    }
    (sdir / SUMMARY_FILE).write_text(json.dumps(summary, indent=2))
    return summary


def parse_stage_range(text: str, n_stages: int) -> list[int]:
    """``"3"`` → [3]; ``"0..5"`` → [0, 1, 2, 3, 4, 5] (inclusive)."""
    try:
        if ".." in text:
            a, b = text.split("..", 1)
            lo, hi = int(a), int(b)
        else:
            lo = hi = int(text)
    except ValueError:
        raise KarlError(f"--stage must be N or A..B (got {text!r})") from None
    if lo > hi:
        raise KarlError(f"--stage {text!r} is reversed: write the lower stage first ({hi}..{lo})")
    if not (0 <= lo <= hi < n_stages):
        raise KarlError(f"--stage {text!r} is outside this curriculum's stages 0..{n_stages - 1}")
    return list(range(lo, hi + 1))


def train_stages(curriculum: Curriculum, stages: list[int], out: Path, **kwargs: Any) -> list[dict[str, Any]]:
    """Run ``stages`` in order, each starting from the previous one's final policy (a stage with tails
    trains them right after it, in order; their summaries follow the stage's in the result).  With
    ``resume``, finished stages and tails are skipped and an interrupted one continues from its
    checkpoint."""
    out = Path(out)
    results = []
    resume = kwargs.pop("resume", False)
    for s in stages:
        for tail in range(len(curriculum.stage(s).tails) + 1):
            sdir = stage_dir(out, s, tail)
            if resume and (sdir / SUMMARY_FILE).is_file():
                done = json.loads((sdir / SUMMARY_FILE).read_text())
                wanted = kwargs.get("steps")
                if tail or done.get("promoted") or wanted is None or done["steps"] >= wanted:
                    results.append(done)  # finished: nothing to resume
                    continue
            r = resume and (sdir / CHECKPOINT_FILE).is_file()
            results.append(train_stage(curriculum, s, out, resume=r, tail=tail, **kwargs))
    return results
