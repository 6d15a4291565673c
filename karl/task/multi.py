"""Many objects in one batch: :func:`make_env` and the older one-env-per-object :class:`MultiObjectEnv`.

A batch over a distribution of shapes is one :class:`~karl.task.env.BatchedEnv` holding per-slot
object tables (``BatchedEnv(..., objects=[...])``): the slots are split as evenly as possible into
contiguous blocks, one per object, and the whole batch is stepped at once; only the per-env MuJoCo
work runs once per object on its own model.  Object ``k`` keys its episodes with row ``1000 · row + k``
and its own episode counter, so episodes stay reproducible.

:class:`MultiObjectEnv` is the former way, kept as the reference the per-slot env is tested against
(``tests/test_env_slots.py``: the same observations, rewards, terminations and outcomes bit for bit):
a list of single-object envs, each with its block of slots, stepped one after the other, so every
object pays the step's whole Python overhead.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from karl.task.config import EnvConfig
from karl.task.env import BatchedEnv, StepResult, slot_counts
from karl.task.rewards import RewardWeights

#: Per-env arrays concatenated over the sub-envs (the attributes the views and evaluation read).
_ARRAYS = (
    "outcome", "time_to_grasp", "ever_lost", "success", "visible", "has_pose", "collision", "dist", "rot_err",
    "phase", "closed", "collision_kind", "collision_phase", "attempts", "closures", "premature", "peak_tcp_speed", "tcp_speed", "lost_time", "lost_search_time", "steps",
    "episode_index", "q", "qvel", "_obs",
)


def object_names(cfg: EnvConfig) -> list[str]:
    """The objects ``cfg.object`` stands for: a name, an alias, or a set (``train``, ``heldout`` …)."""
    from karl.objects.sets import resolve_objects

    return resolve_objects(cfg.object)


def make_env(num_envs: int, cfg: EnvConfig | None = None, reward_weights: RewardWeights | None = None,
             *, seed: int | None = 0, obj=None, row: int = 0, grouped: bool = True):
    """A :class:`BatchedEnv` for one object or, with per-slot object tables, for a set of them
    (``grouped=False``: a :class:`MultiObjectEnv` of single-object envs instead)."""
    from karl.task.config import load_env_config
    from karl.task.env import _resolve_object

    cfg = cfg or load_env_config()
    if obj is not None:
        return BatchedEnv(num_envs, cfg, reward_weights, seed=seed, obj=obj, row=row)
    names = object_names(cfg)
    if len(names) == 1:
        return BatchedEnv(num_envs, dataclasses.replace(cfg, object=names[0]), reward_weights, seed=seed, row=row)
    if not grouped:
        return MultiObjectEnv(num_envs, cfg, names, reward_weights, seed=seed, row=row)
    objects = [_resolve_object(nm) for nm in names[:num_envs]]
    return BatchedEnv(num_envs, cfg, reward_weights, seed=seed, row=row, objects=objects)


class MultiObjectEnv:
    """``num_envs`` slots split as evenly as possible over ``names`` (module docstring)."""

    def __init__(self, num_envs: int, cfg: EnvConfig, names: list[str], reward_weights: RewardWeights | None = None,
                 *, seed: int | None = 0, row: int = 0) -> None:
        if num_envs < len(names):
            names = names[:num_envs]
        counts = slot_counts(num_envs, len(names))
        # one collision worker process per object would oversubscribe the cores
        sub_cfg = [dataclasses.replace(cfg, object=nm, collision_worker=False) for nm in names]
        self.envs = [BatchedEnv(int(c), sc, reward_weights, seed=seed, row=1000 * row + k)
                     for k, (c, sc) in enumerate(zip(counts, sub_cfg))]
        self.names = names
        self.cfg = cfg
        self.n = int(num_envs)
        self.bounds = np.concatenate([[0], np.cumsum(counts)])
        self.object_id = np.repeat(np.arange(len(names)), counts)

    def __getattr__(self, name: str):
        if name in _ARRAYS:
            return np.concatenate([getattr(e, name) for e in self.envs], axis=0)
        if name == "episode_term_sums":
            return np.concatenate([e.episode_term_sums for e in self.envs], axis=1)
        raise AttributeError(name)

    def _split(self, idx: np.ndarray):
        for k, e in enumerate(self.envs):
            lo, hi = self.bounds[k], self.bounds[k + 1]
            sel = idx[(idx >= lo) & (idx < hi)]
            yield k, e, sel - lo

    def seed(self, seed: int | None, row: int | None = None) -> None:
        for k, e in enumerate(self.envs):
            e.seed(seed, None if row is None else 1000 * row + k)

    def reset(self, idx: np.ndarray) -> np.ndarray:
        idx = np.asarray(idx, int).reshape(-1)
        for _, e, local in self._split(idx):
            if local.size:
                e.reset(local)
        return self._obs

    def step(self, action: np.ndarray) -> StepResult:
        a = np.asarray(action)
        parts = [e.step(a[self.bounds[k]: self.bounds[k + 1]]) for k, e in enumerate(self.envs)]
        terms = {k: np.concatenate([p.terms[k] for p in parts]) for k in parts[0].terms}
        return StepResult(
            np.concatenate([p.obs for p in parts]), np.concatenate([p.reward for p in parts]),
            np.concatenate([p.terminated for p in parts]), np.concatenate([p.truncated for p in parts]), terms,
        )

    def close(self) -> None:
        for e in self.envs:
            e.close()
