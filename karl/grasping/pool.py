"""Grasp pools: sample, verify in physics, rank and store next to the object (``grasps.npz``);
load an object together with its pool (:func:`load_target`).

File layout (``numpy.savez``; G candidates, sorted best first, held ones before the rest):

============== ========== ====================================================
key            shape      meaning
============== ========== ====================================================
T_obj_grasp    (G, 4, 4)  TCP pose in the object frame (z approach, x closing)
width          (G,)       object width between the contacts (m)
score          (G,)       final score in [0, 1] (0 for grasps that failed)
analytic       (G,)       sampler score (friction-cone alignment, torque)
held           (G,)       bool, nominal physics trial held
trials_held    (G,)       held trials out of ``trials`` (nominal + perturbed)
trials         (G,)       trials run: 1 (nominal failed), 1 + n_perturbed, + refine_trials for the best
drift          (G,)       object slip relative to the gripper in the nominal trial (m)
seed           ()         RNG seed
seconds        ()         wall time of sampling + verification (s)
version        ()         file version (1)
============== ========== ====================================================

Final score = analytic × held fraction × exp(-drift / 5 mm).  Ranking runs twice: after the
first pass (nominal + ``n_perturbed`` trials each) the ``refine_top`` best grasps get
``refine_trials`` more perturbed trials, so the head of the pool is ordered by a measured
hold rate rather than by a lucky 5 of 5.

The registry (:mod:`karl.objects.registry`) only records where a pool lives
(``ObjectSpec.grasps_file``); reading it happens here, in :func:`load_target` /
:func:`with_grasp_pool`, so that ``objects`` never imports ``grasping``.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from karl.errors import KarlError
from karl.objects.registry import load_object, spec_from_entry
from karl.objects.spec import ObjectSpec

POOL_VERSION = 1


class GraspPoolError(KarlError):
    """A grasp pool cannot be built or read."""


@dataclass(frozen=True)
class GraspPool:
    """A ranked, verified grasp pool (see the module docstring for the fields)."""

    T_obj_grasp: np.ndarray
    width: np.ndarray
    score: np.ndarray
    analytic: np.ndarray
    held: np.ndarray
    trials_held: np.ndarray
    trials: np.ndarray
    drift: np.ndarray
    seed: int = 0
    seconds: float = 0.0

    def __len__(self) -> int:
        return len(self.width)

    @property
    def n_held(self) -> int:
        return int(self.held.sum())

    def summary(self) -> dict:
        """JSON-ready summary numbers."""
        top_held, top_trials = self.trials_held[self.held][:10], self.trials[self.held][:10]
        return {
            "candidates": len(self),
            "verified": self.n_held,
            "robust": int(np.sum(self.held & (self.trials_held == self.trials))),
            "trials": int(self.trials.sum()),
            "top10_trial_hold_rate": float(top_held.sum() / max(1, top_trials.sum())),
            "seconds": round(float(self.seconds), 2),
            "seed": int(self.seed),
        }


def save_grasp_pool(path: Path, pool: GraspPool) -> None:
    """Write ``pool`` to ``path`` atomically (temporary file + rename)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp.npz")
    np.savez(
        tmp, T_obj_grasp=pool.T_obj_grasp, width=pool.width, score=pool.score, analytic=pool.analytic,
        held=pool.held, trials_held=pool.trials_held, trials=pool.trials, drift=pool.drift,
        seed=pool.seed, seconds=pool.seconds, version=POOL_VERSION,
    )
    os.replace(tmp, path)


def load_grasp_pool(path: Path) -> GraspPool:
    """Read a pool written by :func:`save_grasp_pool`."""
    try:
        with np.load(Path(path)) as z:
            if int(z["version"]) != POOL_VERSION:
                raise GraspPoolError(f"{path}: grasp pool version {int(z['version'])} is not {POOL_VERSION}")
            return GraspPool(
                T_obj_grasp=z["T_obj_grasp"], width=z["width"], score=z["score"], analytic=z["analytic"],
                held=z["held"].astype(bool), trials_held=z["trials_held"], trials=z["trials"],
                drift=z["drift"], seed=int(z["seed"]), seconds=float(z["seconds"]),
            )
    except (OSError, KeyError, ValueError) as e:
        raise GraspPoolError(f"cannot read grasp pool {path}: {e}") from None


def with_grasp_pool(obj: ObjectSpec, *, only_held: bool = True, require: bool = True) -> ObjectSpec:
    """``obj`` with its grasp pool loaded from ``obj.grasps_file`` into ``T_obj_grasp`` / ``grasp_scores``.

    Grasps are TCP poses (G, 4, 4) in the object frame, best first.  A spec without a pool
    file (the primitives, with their analytic grasps) comes back unchanged unless it has no
    grasps at all.

    Args:
        obj: from :func:`karl.objects.load_object` (or any spec).
        only_held: keep only the grasps that held in physics verification.
        require: raise when the result has no grasp (the env and the pipeline need one).
    Raises:
        GraspPoolError: unreadable pool, or no grasp while ``require``.
    """
    if obj.grasps_file is not None:
        pool = load_grasp_pool(obj.grasps_file)
        sel = pool.held if only_held else np.ones(len(pool), bool)
        obj = dataclasses.replace(obj, T_obj_grasp=pool.T_obj_grasp[sel], grasp_scores=pool.score[sel])
    if require and len(obj.T_obj_grasp) == 0:
        where = f" ({obj.grasps_file} holds no verified grasp)" if obj.grasps_file else ""
        raise GraspPoolError(f"object {obj.name!r} has no grasp pool{where}: run `karl grasps {obj.name!r}`")
    return obj


def load_target(
    name: str, registry: Path | str | None = None, *, only_held: bool = True, require: bool = True
) -> ObjectSpec:
    """The target object ``name`` (name, alias or primitive) with its verified grasp pool loaded.

    This is the loader for callers that grasp the object (the env, the pipeline, evaluations);
    :func:`karl.objects.load_object` gives the same spec without grasps.

    Args:
        name: object name or alias (case-insensitive); ``box``/``cylinder``/``sphere`` too.
        registry: user registry folder (default: see :func:`karl.objects.user_registry_dir`).
        only_held: keep only grasps that held in physics verification.
        require: raise :class:`GraspPoolError` when the object has no grasp.
    Raises:
        UnknownNameError: no such object.  GraspPoolError: see :func:`with_grasp_pool`.
    """
    return with_grasp_pool(load_object(name, registry), only_held=only_held, require=require)


def rank(T, width, analytic, held, trials_held, trials, drift, seed=0, seconds=0.0) -> GraspPool:
    """Final scores and best-first order (held before failed)."""
    frac = trials_held / np.maximum(1, trials)
    d = np.nan_to_num(drift, nan=1.0)
    score = np.where(held, analytic * frac * np.exp(-d / 0.005), 0.0)
    order = np.lexsort((-score, ~held))
    return GraspPool(T[order], width[order], score[order], analytic[order], held[order], trials_held[order],
                     trials[order], drift[order], seed, seconds)


def build_grasp_pool(
    entry,
    *,
    n: int = 200,
    seed: int = 0,
    progress: Callable[[str, int, int], None] | None = None,
    sampler_cfg=None,
    verify_cfg=None,
    refine_top: int = 30,
    refine_trials: int = 10,
    save: bool = True,
    force: bool = False,
) -> GraspPool:
    """Sample ``n`` antipodal candidates for a registry object, verify them in physics, rank, store.

    The pool goes to ``entry.pool_target``: the object's folder, or for a built-in object the
    user registry's override (built-in assets are never written).

    Args:
        entry: :class:`karl.objects.registry.ObjectEntry`.
        n: candidates to sample and verify.
        seed: RNG seed (sampling and perturbations).
        progress: ``(stage, done, total)`` callback, stage ``"sample"``, ``"verify"`` or ``"refine"``.
        refine_top / refine_trials: extra perturbed trials for the best grasps of the first pass.
        save: write the pool (to ``entry.pool_target``).
        force: replace a pool already there (else that is an error, raised before any work).
    Raises:
        GraspPoolError: bad ``n`` or ``seed``; a pool already there without ``force``; no candidate
            sampled; or, with ``save``, not one candidate held (nothing is written then).
    """
    import trimesh

    from karl.grasping.gripper_rig import GripperRig
    from karl.grasping.sampling import AntipodalSampler
    from karl.grasping.verify import VerifyConfig, perturb, run_trial, verify_grasps

    if n <= 0:
        raise GraspPoolError(f"number of candidates must be positive (got {n})")
    if seed < 0:
        raise GraspPoolError(f"seed must be ≥ 0 (got {seed})")
    target = Path(entry.pool_target)
    if save:
        check_pool_target(entry.name, target, force)
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    obj = spec_from_entry(entry)
    mesh = trimesh.load(entry.folder / entry.meta.visual_mesh, force="mesh", process=False)
    rig = GripperRig(obj)
    sampler = AntipodalSampler(sampler_cfg, rig=rig)
    cand = sampler.generate(obj, mesh, n, rng, progress=(lambda k, t: progress("sample", k, t)) if progress else None)
    if len(cand) == 0:
        raise GraspPoolError(f"{entry.name}: no collision-free antipodal grasp found for the 2F-85")
    if progress:
        progress("sample", n, n)
    vcfg = verify_cfg or VerifyConfig()
    res = verify_grasps(rig, cand.T_obj_grasp, cand.width, vcfg, rng,
                        progress=(lambda k, t: progress("verify", k, t)) if progress else None)
    first = rank(cand.T_obj_grasp, cand.width, cand.score, res.held, res.trials_held, res.trials, res.drift)
    trials_held, trials = first.trials_held.copy(), first.trials.copy()
    k_top = min(refine_top, first.n_held)
    for k in range(k_top):
        for _ in range(refine_trials):
            Tp = perturb(first.T_obj_grasp[k], rng, vcfg.perturb_pos, vcfg.perturb_rot_deg)
            trials_held[k] += int(run_trial(rig, Tp, float(first.width[k]), vcfg).held)
        trials[k] += refine_trials
        if progress:
            progress("refine", k + 1, k_top)
    pool = rank(first.T_obj_grasp, first.width, first.analytic, first.held, trials_held, trials, first.drift,
                seed, time.perf_counter() - t0)
    if save:
        if pool.n_held == 0:
            raise GraspPoolError(
                f"{entry.name}: none of the {len(pool)} candidates held in physics; no pool written "
                "(try more candidates with --n, or check the object's size and mass)"
            )
        save_grasp_pool(target, pool)
    return pool


def check_pool_target(name: str, target: Path, force: bool) -> None:
    """Before building a pool: refuse to replace one without ``force``; make sure the folder can be written."""
    if target.exists() and not force:
        try:
            old = load_grasp_pool(target)
            what = f"{old.n_held} held of {len(old)} candidates"
        except GraspPoolError:
            what = "unreadable"
        raise GraspPoolError(f"{name!r} already has a grasp pool ({what}) at {target}; pass --force to replace it")
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise GraspPoolError(f"cannot write the grasp pool of {name!r} into {target.parent}: {e.strerror}") from None
    if not os.access(target.parent, os.W_OK):
        raise GraspPoolError(f"cannot write the grasp pool of {name!r}: {target.parent} is not writable")
