"""Throughput of a batch over many objects: per-slot object tables against one env per object.

:func:`compare` builds both envs over the same objects (``make_env(..., grouped=True)``: one
:class:`~karl.task.env.BatchedEnv` with per-slot object tables; ``grouped=False``: the
:class:`~karl.task.multi.MultiObjectEnv` of single-object envs stepped one after the other) and times
``repeats`` windows of ``steps`` batch steps each, the two taking turns so a busy spell on a loaded
machine hits both.  Random actions, finished envs reset at once (as the VecEnv does), one untimed
warm-up window each.  An env-step is one env advanced by one control step.  A third env, all slots
on the set's first object (``one_object``), takes its turn too: the ceiling without any per-object work.

``python -m karl.bench.env_slots [--envs 256] [--steps 50] [--repeats 3] [--objects train]
[--curriculum karl] [--stage 5]`` prints JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from typing import Any

import numpy as np


def _window(env, steps: int, rng: np.random.Generator) -> float:
    """Seconds for ``steps`` batch steps with random actions and resets of finished envs."""
    n = env.n
    t0 = time.perf_counter()
    for _ in range(steps):
        r = env.step(rng.uniform(-1.0, 1.0, (n, 7)))
        done = np.flatnonzero(r.terminated | r.truncated)
        if done.size:
            env.reset(done)
    return time.perf_counter() - t0


def compare(num_envs: int = 256, steps: int = 50, repeats: int = 3, objects: str = "train",
            curriculum: str = "karl", stage: int = 5, seed: int = 0) -> dict[str, Any]:
    """env-steps/s of the per-slot env and of MultiObjectEnv, per window, and their ratio (module doc)."""
    from karl.control.curriculum import load_curriculum
    from karl.task.multi import make_env

    st = load_curriculum(curriculum).stages[stage]
    cfg = st.env_config().replace(object=objects)
    envs = {"slots": make_env(num_envs, cfg, st.reward, seed=seed),
            "per_object": make_env(num_envs, cfg, st.reward, seed=seed, grouped=False)}
    envs["one_object"] = make_env(num_envs, cfg.replace(object=envs["slots"].names[0]), st.reward, seed=seed)
    rates: dict[str, list[float]] = {k: [] for k in envs}
    try:
        for name, env in envs.items():  # warm-up: numba kernels, first closures and losses
            _window(env, max(5, steps // 5), np.random.default_rng(99))
        for r in range(repeats):
            for name, env in envs.items():
                dt = _window(env, steps, np.random.default_rng(r))
                rates[name].append(num_envs * steps / dt)
    finally:
        for env in envs.values():
            env.close()
    med = {k: float(np.median(v)) for k, v in rates.items()}
    return {
        "num_envs": num_envs, "steps": steps, "repeats": repeats, "objects": objects,
        "n_objects": len(envs["slots"].names), "one_object": envs["slots"].names[0],
        "config": f"{curriculum} stage {stage}",
        "env_steps_per_s": rates, "median": med, "ratio_of_medians": med["slots"] / med["per_object"],
        "ratio_per_window": [a / b for a, b in zip(rates["slots"], rates["per_object"])],
        "load_average": list(os.getloadavg()),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m karl.bench.env_slots", description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=int, nargs="+", default=[256])
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--objects", default="train")
    ap.add_argument("--curriculum", default="karl")
    ap.add_argument("--stage", type=int, default=5)
    a = ap.parse_args(argv)
    out = [compare(n, a.steps, a.repeats, a.objects, a.curriculum, a.stage) for n in a.envs]
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
