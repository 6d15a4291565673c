"""Seed sweeps on Ray: one curriculum run per seed as a Ray task, then a summary over seeds.

``run_sweep("karl", [0, 1, 2, 3, 4], out)`` starts (or joins) a Ray cluster and submits one task
per seed; each task is :func:`karl.control.train.train_stages` on the curriculum's stages with its
own run directory ``<out>/seed<k>`` (stage folders, ``checkpoint.pt`` every ``checkpoint_every``
env steps, ``policy.pt``, ``summary.json``), so ``resume=True`` continues every seed where it stopped
and skips the stages it finished.  The summary (also ``<out>/sweep.json``) gives each seed's
final-stage success rate and their mean ± standard deviation.

The success rate is the training statistic that decides promotion (the rolling success over the
stage's ``window`` episodes at the end of the stage), not an independent evaluation: judge the
policies with ``karl eval stage`` for that.

Ray is the optional extra ``sweep`` (``pip install "karl[sweep]"``).  Without ``address`` a local
Ray is started with ``num_cpus`` CPUs, no dashboard and a small object store, and shut down at the
end; with ``address`` (``ray://HOST:10001`` for Ray Client, ``HOST:6379`` or ``auto``) the tasks run
on that cluster, whose nodes need karl installed; ``out`` is then a path on the workers, and
``resume`` needs it on a shared file system.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from karl.errors import KarlError
from karl.extras import require_extra

log = logging.getLogger(__name__)

SWEEP_FILE = "sweep.json"
#: Object store of a local Ray, bytes: tasks return small summaries only (Ray's minimum is 75 MiB).
LOCAL_OBJECT_STORE_BYTES = 128 * 1024**2


def parse_seeds(text: str) -> list[int]:
    """``"0..4"`` → [0, 1, 2, 3, 4] (inclusive); ``"3"`` → [3]; ``"0,2,7"`` → [0, 2, 7]; seeds ≥ 0, unique."""
    try:
        if ".." in text:
            a, b = text.split("..", 1)
            seeds = list(range(int(a), int(b) + 1))
        else:
            seeds = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise KarlError(f"--seeds must be A..B or a comma list such as 0,2,7 (got {text!r})") from None
    if not seeds:
        raise KarlError(f"--seeds {text!r} names no seed")
    if min(seeds) < 0:
        raise KarlError(f"--seeds must be ≥ 0 (got {text!r})")
    if len(set(seeds)) != len(seeds):
        raise KarlError(f"--seeds {text!r} repeats a seed")
    return seeds


def seed_dir(out: Path, seed: int) -> Path:
    """Run directory of one seed: ``<out>/seed<k>``."""
    return Path(out) / f"seed{seed}"


def train_seed(
    curriculum: str,
    stages: list[int],
    out: str,
    seed: int,
    *,
    steps: int | None = None,
    n_envs: int | None = None,
    resume: bool = False,
    checkpoint_every: int = 500_000,
) -> dict[str, Any]:
    """One seed's curriculum run (the body of a Ray task); returns its per-stage summaries.

    ``out`` is the seed's own run directory.  Runs in a Ray worker, so it takes plain values and
    loads the curriculum itself.
    """
    from karl.control.curriculum import load_curriculum
    from karl.control.train import train_stages

    t0 = time.perf_counter()
    cur = load_curriculum(curriculum)
    results = train_stages(cur, stages, Path(out), steps=steps, n_envs=n_envs, seed=seed, resume=resume,
                           checkpoint_every=checkpoint_every)
    return {"seed": seed, "run_dir": out, "stages": results, "task_wall_s": time.perf_counter() - t0}


def summarize(curriculum: str, stages: list[int], runs: list[dict[str, Any]], failed: dict[int, str]) -> dict[str, Any]:
    """Per-seed final-stage success and its mean ± std over the seeds that finished.

    ``std`` is the sample standard deviation (ddof = 1; 0 for a single seed).  ``per_stage`` gives
    the same for every stage.
    """

    def stats(values: list[float]) -> dict[str, float | int | None]:
        n = len(values)
        if n == 0:
            return {"n": 0, "mean": None, "std": None}
        mean = sum(values) / n
        var = sum((v - mean) ** 2 for v in values) / (n - 1) if n > 1 else 0.0
        return {"n": n, "mean": mean, "std": math.sqrt(var)}

    runs = sorted(runs, key=lambda r: r["seed"])
    per_seed = []
    for r in runs:
        last = r["stages"][-1]
        per_seed.append({
            "seed": r["seed"], "run_dir": r["run_dir"], "success_rate": float(last["success_rate"]),
            "final_stage": int(last["stage"]), "steps": int(sum(s["steps"] for s in r["stages"])),
            "wall_s": float(sum(s["wall_s"] for s in r["stages"])),
            "promoted": [bool(s["promoted"]) for s in r["stages"]],
        })
    final = stats([p["success_rate"] for p in per_seed])
    per_stage = {}
    for i, s in enumerate(stages):
        per_stage[str(s)] = stats([float(r["stages"][i]["success_rate"]) for r in runs])
    return {
        "curriculum": curriculum, "stages": stages, "seeds": sorted([r["seed"] for r in runs] + list(failed)),
        "success_mean": final["mean"], "success_std": final["std"], "n_finished": final["n"],
        "per_seed": per_seed, "per_stage": per_stage,
        "failed": {str(k): v for k, v in sorted(failed.items())},
        "runs": runs,
    }


def run_sweep(
    curriculum: str,
    seeds: list[int],
    out: Path,
    *,
    stages: list[int] | None = None,
    steps: int | None = None,
    n_envs: int | None = None,
    resume: bool = False,
    checkpoint_every: int = 500_000,
    address: str | None = None,
    num_cpus: int | None = None,
    cpus_per_seed: float = 1.0,
    on_seed_done: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Train ``curriculum`` once per seed as Ray tasks; returns (and writes to ``<out>/sweep.json``) the summary.

    Args:
        curriculum: curriculum name (``karl``, ``earl``, …).
        seeds: one run per seed, each in ``<out>/seed<k>``.
        out: sweep directory.
        stages: stages to run in order (default: all of the curriculum's).
        steps, n_envs, checkpoint_every: as in :func:`karl.control.train.train_stage` (env steps per
            stage, parallel envs, checkpoint interval in env steps).
        resume: continue each seed from its checkpoints, skipping finished stages.
        address: Ray cluster to join; None starts a local Ray (shut down on return).
        num_cpus: CPUs of the local Ray (default: the seeds' share, at most this machine's).
        cpus_per_seed: CPUs Ray reserves for each task.
        on_seed_done: called with each seed's result as it arrives (or ``{"seed", "error"}``).

    A seed whose task fails does not stop the others; the summary lists it under ``failed``.
    """
    from karl.control.curriculum import load_curriculum

    cur = load_curriculum(curriculum)  # fail here, not in every worker, on a bad name
    stages = list(range(len(cur.stages))) if stages is None else list(stages)
    for s in stages:
        cur.stage(s)
    if not seeds:
        raise KarlError("a sweep needs at least one seed")
    if cpus_per_seed <= 0:
        raise KarlError(f"--cpus-per-seed must be positive (got {cpus_per_seed})")
    ray = require_extra("ray", "sweep", "karl sweep")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    started = _init_ray(ray, address, num_cpus, len(seeds), cpus_per_seed)
    runs: list[dict[str, Any]] = []
    failed: dict[int, str] = {}
    try:
        cluster = {"address": address or "local", "cpus": float(ray.cluster_resources().get("CPU", 0.0))}
        task = ray.remote(num_cpus=cpus_per_seed, max_retries=0)(train_seed)
        pending = {
            task.remote(cur.name, stages, str(seed_dir(out, s)), s, steps=steps, n_envs=n_envs, resume=resume,
                        checkpoint_every=checkpoint_every): s
            for s in seeds
        }
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            ref = done[0]
            seed = pending.pop(ref)
            try:
                result = ray.get(ref)
            except Exception as e:  # noqa: BLE001 - a RayTaskError wraps whatever the task raised
                failed[seed] = _one_line(e)
                log.warning("seed %d failed: %s", seed, failed[seed])
                result = {"seed": seed, "error": failed[seed]}
            else:
                runs.append(result)
            if on_seed_done:
                on_seed_done(result)
    finally:
        if started:
            ray.shutdown()
    summary = {**summarize(cur.name, stages, runs, failed), "ray": cluster}
    (out / SWEEP_FILE).write_text(json.dumps(summary, indent=2))
    return summary


def _init_ray(ray: Any, address: str | None, num_cpus: int | None, n_seeds: int, cpus_per_seed: float) -> bool:
    """Join ``address`` or start a local Ray; True when this call started it (so it shuts it down).

    A Ray the caller already initialised is used as it is.
    """
    if ray.is_initialized():
        return False
    try:
        if address:
            ray.init(address=address, logging_level=logging.WARNING, log_to_driver=False)
        else:
            cpus = num_cpus or min(os.cpu_count() or 1, max(1, math.ceil(n_seeds * cpus_per_seed)))
            if cpus < cpus_per_seed:
                raise KarlError(f"--num-cpus {cpus} is less than --cpus-per-seed {cpus_per_seed}: no seed could run")
            ray.init(num_cpus=cpus, include_dashboard=False, object_store_memory=LOCAL_OBJECT_STORE_BYTES,
                     logging_level=logging.WARNING, log_to_driver=False)
    except KarlError:
        raise
    except Exception as e:  # noqa: BLE001 - connection errors come in several types
        where = f"the Ray cluster at {address}" if address else "a local Ray"
        raise KarlError(f"could not start or join {where}: {_one_line(e)}") from None
    return True


def _one_line(e: BaseException) -> str:
    """The last non-empty line of an exception's message (a Ray task error carries a traceback)."""
    cause = getattr(e, "cause", None)
    text = str(cause if isinstance(cause, BaseException) else e).strip()
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    return f"{type(cause or e).__name__}: {lines[-1] if lines else ''}"
