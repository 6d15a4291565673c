"""Measured model of (re-)registration for the batched env: success rate and latency.

The batched training/eval env uses oracle perception (:mod:`karl.perception.oracle`).  Without
this model it would hand back the pose the instant the object is visible again after a tracking
loss, which the rendered pipeline cannot do.  Instead the env asks this model whether a
registration attempt succeeds and how long it takes:

* **seeded** re-registration (KARL §IV-B): :class:`~karl.perception.registration.IcpRegistrar`
  seeded with the EKF mean in camera coordinates (≤ 60 hypotheses).  Its success depends on how
  far the seed is from the truth, tabled in bins of the seed's position error (m) and rotation
  error (geodesic angle between the seed's and the true rotation, rad, *not* reduced by the
  object's symmetry);
* **cold** registration (no prior): KARL's fallback after a failed seeded attempt, and the only
  kind available without a seed (EARL has no seeded re-registration).

The numbers are **measured** by :func:`measure_registration_model` on rendered depth and masks
of the wrist camera and stored in ``karl/config/registration_model.toml``::

    python -m karl.perception.registration_model --measure          # measure and rewrite the TOML
    python -m karl.perception.registration_model --measure --dry-run
    python -m karl.perception.registration_model                    # print the shipped table

Success is judged as the rest of :mod:`karl.perception` judges poses: a pose was returned (its
score passed ``registration.min_score``), its translation error is ≤ ``success_pos_m`` and its
symmetry-aware rotation error (:func:`~karl.perception.metrics.rotation_error`) ≤
``success_rot_deg``.  A failure is either *rejected* (no pose: the pipeline knows and falls back
to a cold start) or a wrong pose accepted; the table counts both as failures and keeps the
rejected count for information.

**Latency convention for the env.**  An attempt started at time ``t0`` uses the frame captured
at ``t0``: its pose (when it succeeds) is the object's pose at ``t0`` (plus the oracle's noise)
and becomes available at ``t0 + latency``; the env converts the latency to control steps.  A
failed attempt also costs its latency before the next one can start (for KARL: a cold attempt on
a new frame).

The sampler, :meth:`RegistrationModel.sample`, is batched and draws nothing itself: the env
passes one uniform number per env (from its own per-episode generator), so episodes are
reproducible.  The same number decides success (``u < rate``) and, rescaled to a uniform within
the outcome (``u / rate`` or ``(u − rate) / (1 − rate)``, independent of the outcome), the
latency quantile, interpolated linearly between the stored quantiles.
"""

from __future__ import annotations

import argparse
import datetime
import json
import logging
import os
import platform
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from pathlib import Path

import numpy as np

from karl.config.schema import builtin_path, check_version, from_dict, read_toml
from karl.geometry.jit import njit

log = logging.getLogger(__name__)

#: Version of ``registration_model.toml`` this schema reads.
REGISTRATION_MODEL_VERSION = 1

#: Name of the pooled table used for objects that were not measured.
DEFAULT_TABLE = "default"

#: Objects measured by default: the six built-in registry objects and the primitive cylinder.
MEASURED_OBJECTS = ("coffee cup", "milk carton", "soda can", "bottle", "cereal box", "toy duck", "cylinder")

#: Bin edges of the seed's position error (m) and rotation error (deg); beyond the last edge the
#: last (worst) bin applies.
POS_EDGES_M = (0.0, 0.02, 0.05, 0.10, 0.20)
ROT_EDGES_DEG = (0.0, 10.0, 30.0, 60.0, 90.0, 180.0)

#: Latency quantile levels stored per object and mode (min, median, p90, max).
LATENCY_QUANTILES = (0.0, 0.5, 0.9, 1.0)

#: A registration succeeds when its pose is within these of the truth (symmetry-aware rotation).
SUCCESS_POS_M = 0.02
SUCCESS_ROT_DEG = 15.0

#: Default trial counts of ``--measure``: seeded trials per (object, bin) and cold trials per object
#: (about 7 min on 2 shared CPU cores for the 7 objects and 20 bins).
DEFAULT_SEEDED_TRIALS = 18
DEFAULT_COLD_TRIALS = 16


# ====================================================================== schema


@dataclass(frozen=True)
class ObjectRegistrationModel:
    """Measured registration outcomes of one object (or the pooled ``default``).

    Seeded arrays are (P, R): P position-error bins × R rotation-error bins.
    """

    seeded_n: tuple[tuple[int, ...], ...]
    """Seeded trials per bin."""
    seeded_k: tuple[tuple[int, ...], ...]
    """Successful seeded trials per bin."""
    seeded_rate: tuple[tuple[float, ...], ...]
    """``seeded_k / seeded_n`` (rounded; the sampler uses the counts)."""
    seeded_rejected: tuple[tuple[int, ...], ...]
    """Failed seeded trials that returned no pose (score below ``min_score``), per bin."""
    seeded_latency_s: tuple[float, ...]
    """Wall time of a seeded attempt at the ``latency_quantiles`` levels, s."""
    cold_n: int
    """Cold trials."""
    cold_k: int
    """Successful cold trials."""
    cold_rate: float
    """``cold_k / cold_n`` (rounded)."""
    cold_rejected: int
    """Failed cold trials that returned no pose."""
    cold_latency_s: tuple[float, ...]
    """Wall time of a cold attempt at the ``latency_quantiles`` levels, s."""


@dataclass(frozen=True)
class RegistrationModel:
    """``registration_model.toml``: measured registration success and latency per object.

    Use :meth:`sample` from the env; :meth:`object_index` maps names to the indices it takes.
    """

    version: int
    source: str
    """Command, date and trial counts that produced the numbers."""
    machine: str
    """Where the latencies were measured (they are this CPU's, not a GPU's)."""
    conditions: str
    """Renderer, views and seeds of the measurement."""
    success_pos_m: float
    """Success: translation error ≤ this, m ..."""
    success_rot_deg: float
    """... and symmetry-aware rotation error ≤ this, deg."""
    pos_edges_m: tuple[float, ...]
    """Edges of the seed position-error bins (P + 1 values from 0, increasing), m."""
    rot_edges_deg: tuple[float, ...]
    """Edges of the seed rotation-error bins (R + 1 values from 0, increasing), deg."""
    latency_quantiles: tuple[float, ...]
    """Quantile levels of the stored latencies (from 0 to 1, increasing)."""
    object: dict[str, ObjectRegistrationModel] = field(default_factory=dict)
    """Object name → its table; ``default`` (pooled) is required."""

    def validate(self) -> None:
        for key, e in (("pos_edges_m", self.pos_edges_m), ("rot_edges_deg", self.rot_edges_deg)):
            if len(e) < 2 or e[0] != 0 or np.any(np.diff(e) <= 0):
                raise ValueError(f"{key} must start at 0 and increase, with at least 2 edges (got {list(e)})")
        q = self.latency_quantiles
        if len(q) < 2 or q[0] != 0 or q[-1] != 1 or np.any(np.diff(q) <= 0):
            raise ValueError(f"latency_quantiles must increase from 0 to 1 (got {list(q)})")
        if self.success_pos_m <= 0 or self.success_rot_deg <= 0:
            raise ValueError("success_pos_m and success_rot_deg must be > 0")
        if DEFAULT_TABLE not in self.object:
            raise ValueError(f"missing the pooled [object.{DEFAULT_TABLE}] table")
        shape = (len(self.pos_edges_m) - 1, len(self.rot_edges_deg) - 1)
        for name, t in self.object.items():
            where = f"object.{name!r}"
            arrs = {}
            for key in ("seeded_n", "seeded_k", "seeded_rate", "seeded_rejected"):
                rows = getattr(t, key)
                if len(rows) != shape[0] or any(len(r) != shape[1] for r in rows):
                    raise ValueError(f"{where}.{key} must be {shape[0]} rows of {shape[1]} (the bins)")
                arrs[key] = np.asarray(rows, float)
            n, k, rej = arrs["seeded_n"], arrs["seeded_k"], arrs["seeded_rejected"]
            if np.any(n < 1) or np.any(k < 0) or np.any(k > n) or np.any(rej < 0) or np.any(rej > n - k):
                raise ValueError(
                    f"{where}: need seeded_n ≥ 1, 0 ≤ seeded_k ≤ seeded_n, 0 ≤ seeded_rejected ≤ failures"
                )
            if np.any(np.abs(arrs["seeded_rate"] - k / n) > 5e-4):
                raise ValueError(f"{where}.seeded_rate differs from seeded_k / seeded_n")
            cold_ok = 0 <= t.cold_k <= t.cold_n and 0 <= t.cold_rejected <= t.cold_n - t.cold_k
            if t.cold_n < 1 or not cold_ok:
                raise ValueError(
                    f"{where}: need cold_n ≥ 1, 0 ≤ cold_k ≤ cold_n, 0 ≤ cold_rejected ≤ failures"
                )
            if abs(t.cold_rate - t.cold_k / t.cold_n) > 5e-4:
                raise ValueError(f"{where}.cold_rate differs from cold_k / cold_n")
            for key in ("seeded_latency_s", "cold_latency_s"):
                lat = np.asarray(getattr(t, key))
                if len(lat) != len(q) or np.any(lat <= 0) or np.any(np.diff(lat) < 0):
                    raise ValueError(f"{where}.{key} must be {len(q)} positive non-decreasing values (s)")

    # ------------------------------------------------------------------ derived arrays
    @property
    def names(self) -> tuple[str, ...]:
        """Table names in index order (``default`` included)."""
        return self._arrays["names"]

    @cached_property
    def _arrays(self) -> dict:
        names = tuple(self.object)
        tabs = [self.object[n] for n in names]
        return {
            "names": names,
            "index": {n: i for i, n in enumerate(names)},
            "default": names.index(DEFAULT_TABLE),
            # inner edges: bin i holds [edge_i, edge_{i+1}); values past the last edge take the last bin
            "pos_inner": np.ascontiguousarray(self.pos_edges_m[1:-1], float),
            "rot_inner": np.ascontiguousarray(np.deg2rad(self.rot_edges_deg[1:-1]), float),
            "seeded_rate": np.ascontiguousarray(
                [np.asarray(t.seeded_k, float) / np.asarray(t.seeded_n, float) for t in tabs]
            ),  # (O, P, R)
            "cold_rate": np.asarray([t.cold_k / t.cold_n for t in tabs], float),  # (O,)
            "levels": np.asarray(self.latency_quantiles, float),  # (Q,)
            "latency": np.ascontiguousarray(
                [[t.seeded_latency_s, t.cold_latency_s] for t in tabs], float
            ),  # (O, 2, Q)
        }

    def object_index(self, names: str | Sequence[str]) -> np.ndarray:
        """(N,) int32 table indices of object names; names without a table get ``default``'s."""
        a = self._arrays
        if isinstance(names, str):
            names = [names]
        return np.asarray([a["index"].get(n, a["default"]) for n in names], np.int32)

    def table(self, name: str) -> ObjectRegistrationModel:
        """The table of ``name``, or the pooled ``default`` when it was not measured."""
        return self.object.get(name, self.object[DEFAULT_TABLE])

    def seeded_rate_at(self, name: str, pos_err_m: float, rot_err_rad: float) -> float:
        """Seeded success rate of ``name`` for one seed error (the bin's rate)."""
        a = self._arrays
        o = a["index"].get(name, a["default"])
        i = int(np.searchsorted(a["pos_inner"], pos_err_m, side="right"))
        j = int(np.searchsorted(a["rot_inner"], rot_err_rad, side="right"))
        return float(a["seeded_rate"][o, i, j])

    # ------------------------------------------------------------------ the env's sampler
    def sample(
        self,
        obj: np.ndarray | Sequence[str],
        seeded: np.ndarray | bool,
        pos_err_m: np.ndarray | float,
        rot_err_rad: np.ndarray | float,
        u: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Outcome of N registration attempts, one per env.

        Args:
            obj: (N,) integer table indices (:meth:`object_index`, compute them once per episode)
                or object names (unknown names use ``default``); one index or name for all envs.
            seeded: (N,) bool or a scalar — True: seeded re-registration, False: cold registration.
            pos_err_m: (N,) or scalar, |t_seed − t_true| of the seed (camera or world frame alike), m.
                Ignored where cold.  NaN counts as the worst bin.
            rot_err_rad: (N,) or scalar, geodesic angle between the seed's and the true rotation,
                rad.  Ignored where cold.  NaN counts as the worst bin.
            u: (N,) uniform numbers in [0, 1) drawn by the env (nothing is drawn here).
        Returns:
            ``success`` (N,) bool — ``u < rate`` of the object's bin — and ``latency_s`` (N,) float —
            the attempt's wall time, s: the pose (of the object at the attempt's start) arrives this
            long after the attempt starts; a failure also takes this long.
        """
        a = self._arrays
        u = np.asarray(u, np.float64)
        if u.ndim != 1:
            raise ValueError(f"u must be (N,), got {u.shape}")
        n = u.shape[0]
        if isinstance(obj, str):
            obj = [obj]
        obj = np.asarray(obj)
        if obj.dtype.kind not in "iu":
            obj = self.object_index(obj.ravel().tolist()).reshape(obj.shape)
        obj = obj.astype(np.int32, copy=False)
        if obj.ndim == 0 or obj.shape == (1,) != (n,):
            obj = np.full(n, int(obj.ravel()[0]), np.int32)
        seeded = np.asarray(seeded, np.bool_)
        pos = np.asarray(pos_err_m, np.float64)
        rot = np.asarray(rot_err_rad, np.float64)
        if seeded.ndim == 0:
            seeded = np.full(n, bool(seeded))
        if pos.ndim == 0:
            pos = np.full(n, float(pos))
        if rot.ndim == 0:
            rot = np.full(n, float(rot))
        if not (obj.shape == seeded.shape == pos.shape == rot.shape == (n,)):
            raise ValueError(
                f"obj, seeded, pos_err_m, rot_err_rad and u must be (N,) alike; got {obj.shape}, "
                f"{seeded.shape}, {pos.shape}, {rot.shape}, {u.shape}"
            )
        # contiguous inputs: one compiled signature of the kernel (a broadcast view would add another)
        obj, seeded, pos, rot, u = (x if x.flags.c_contiguous else np.ascontiguousarray(x)
                                    for x in (obj, seeded, pos, rot, u))
        success = np.empty(n, np.bool_)
        latency = np.empty(n, np.float64)
        _sample_kernel(
            obj, seeded, pos, rot, u, a["pos_inner"], a["rot_inner"], a["seeded_rate"], a["cold_rate"],
            a["levels"], a["latency"], success, latency,
        )
        return success, latency


@njit
def _sample_kernel(obj, seeded, pos, rot, u, pos_inner, rot_inner, seeded_rate, cold_rate, levels, latency,
                   success_out, latency_out):
    """Per env: the bin's rate (seeded) or the cold rate; ``success = u < rate``; ``u`` rescaled to a
    uniform within the outcome picks the latency quantile, linear between the stored levels."""
    n_obj = cold_rate.shape[0]
    n_pos, n_rot, n_q = pos_inner.shape[0], rot_inner.shape[0], levels.shape[0]
    for e in range(u.shape[0]):
        o = obj[e]
        ue = u[e]
        if o < 0 or o >= n_obj:
            raise ValueError("object index out of range")
        if not (ue >= 0.0 and ue < 1.0):
            raise ValueError("u must lie in [0, 1)")
        if seeded[e]:
            i = 0
            while i < n_pos and not (pos[e] < pos_inner[i]):  # NaN → last bin
                i += 1
            j = 0
            while j < n_rot and not (rot[e] < rot_inner[j]):
                j += 1
            p = seeded_rate[o, i, j]
            m = 0
        else:
            p = cold_rate[o]
            m = 1
        ok = ue < p
        success_out[e] = ok
        if ok:
            v = ue / p
        elif p < 1.0:
            v = (ue - p) / (1.0 - p)
        else:
            v = 0.0
        v = min(max(v, 0.0), 1.0)
        k = 0
        while k < n_q - 2 and v >= levels[k + 1]:
            k += 1
        f = (v - levels[k]) / (levels[k + 1] - levels[k])
        latency_out[e] = latency[o, m, k] + f * (latency[o, m, k + 1] - latency[o, m, k])


@lru_cache(maxsize=8)
def load_registration_model(path: Path | None = None) -> RegistrationModel:
    """Load ``registration_model.toml`` (the built-in one unless ``path`` is given); a bad file is a
    one-line :class:`~karl.errors.ConfigError` naming the file and key."""
    path = Path(path or builtin_path("registration_model"))
    data = read_toml(path)
    check_version(data, REGISTRATION_MODEL_VERSION, str(path))
    return from_dict(RegistrationModel, data, str(path))


# ====================================================================== statistics


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval (95% for z = 1.96) of a success rate ``k / n``."""
    if n <= 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, float(c - h)), min(1.0, float(c + h)))


def _quantiles(xs: Sequence[float], levels: Sequence[float] = LATENCY_QUANTILES) -> list[float]:
    if not len(xs):
        return [float("nan")] * len(levels)
    return [float(v) for v in np.quantile(np.asarray(xs, float), levels)]


# ====================================================================== measurement


def perturb_seed(
    T_cam_obj: np.ndarray, pos_err_m: float, rot_err_rad: float, rng: np.random.Generator
) -> np.ndarray:
    """A seed pose: ``T_cam_obj`` moved by ``pos_err_m`` along a uniform random direction and
    turned by ``rot_err_rad`` about a uniform random axis (camera frame, left-multiplied)."""
    from karl.geometry import quat_to_mat, rotvec_to_quat

    d = rng.standard_normal(3)
    a = rng.standard_normal(3)
    T = np.array(T_cam_obj, float, copy=True)
    T[:3, 3] += pos_err_m * d / np.linalg.norm(d)
    T[:3, :3] = quat_to_mat(rotvec_to_quat(rot_err_rad * a / np.linalg.norm(a))) @ T[:3, :3]
    return T


def _judge(res, T_gt: np.ndarray, sym) -> dict:
    from karl.perception.metrics import rotation_error, translation_error

    if not res.ok:
        return {"ok": False, "success": False, "t_err_mm": float("nan"), "r_err_deg": float("nan")}
    te = float(translation_error(res.T_cam_obj, T_gt))
    re = float(np.rad2deg(rotation_error(res.T_cam_obj, T_gt, sym)))
    return {
        "ok": True,
        "success": bool(te <= SUCCESS_POS_M and re <= SUCCESS_ROT_DEG),
        "t_err_mm": te * 1e3,
        "r_err_deg": re,
    }


def _machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return f"{cpu}, {os.cpu_count()} cores visible (shared), load average {load:.1f} at start"


def measure_registration_model(
    objects: Sequence[str] | None = None,
    trials: int = DEFAULT_SEEDED_TRIALS,
    seed: int = 0,
    *,
    cold_trials: int | None = None,
    pos_edges_m: Sequence[float] = POS_EDGES_M,
    rot_edges_deg: Sequence[float] = ROT_EDGES_DEG,
    cfg=None,
) -> dict:
    """Run the real rendered registration and tabulate success and latency per object.

    For each object, ``trials`` random views are rendered (half upright on the table, half at an
    arbitrary orientation up to 8 cm above it; the arm at home moved by up to the camera-sway
    amplitude per joint, as in :func:`~karl.perception.evaluate.registration_trials`).  On each
    view the :class:`~karl.perception.registration.IcpRegistrar` runs once per seed-error bin,
    seeded with the true camera-frame pose perturbed by a position error and a rotation error
    drawn uniformly within the bin (random direction and axis) — a paired design, every bin sees
    the same views — and, on the first ``cold_trials`` views, once cold.

    Args:
        objects: object names (default :data:`MEASURED_OBJECTS`).
        trials: seeded trials per (object, bin) = views per object.
        seed: seeds views, depth noise and perturbations.
        cold_trials: cold trials per object (default ``min(trials, 2 * trials // 3)``).
        pos_edges_m, rot_edges_deg: bin edges of the seed error.
        cfg: perception config (built-in by default).
    Returns:
        JSON-able dict: ``objects`` (name → counts and latencies as stored in the TOML),
        ``default`` (pooled), ``trials`` (one record per attempt), the bins and conditions.
    """
    from karl.perception.camera import WristCamera  # noqa: F401  (GL set-up on import)
    from karl.perception.config import load_perception_config
    from karl.perception.evaluate import CAMERA_SWAY_AMPLITUDE, PerceptionSim, _random_view_pose, load_object
    from karl.perception.metrics import object_symmetry
    from karl.perception.registration import IcpRegistrar
    from karl.geometry import invert

    cfg = cfg or load_perception_config()
    objects = tuple(objects) if objects else MEASURED_OBJECTS
    if DEFAULT_TABLE in objects:
        raise ValueError(f"{DEFAULT_TABLE!r} is reserved for the pooled table")
    if trials < 1:
        raise ValueError("trials must be ≥ 1")
    cold_trials = min(trials, max(1, 2 * trials // 3)) if cold_trials is None else cold_trials
    if not 1 <= cold_trials <= trials:
        raise ValueError("cold_trials must be in [1, trials]")
    pe = np.asarray(pos_edges_m, float)
    re = np.deg2rad(np.asarray(rot_edges_deg, float))
    P, R = len(pe) - 1, len(re) - 1
    machine = _machine()
    t_start = time.perf_counter()
    records: list[dict] = []
    per_obj: dict[str, dict] = {}
    width = height = None
    for oi, name in enumerate(objects):
        t_obj = time.perf_counter()
        sim = PerceptionSim(load_object(name))
        width, height = sim.camera.cfg.width, sim.camera.cfg.height
        try:
            reg = IcpRegistrar(sim.obj, cfg)
            sym = object_symmetry(sim.obj)
            rng = np.random.default_rng([seed, oi])
            for v in range(trials):
                upright = v % 2 == 0
                T_w = _random_view_pose(sim, rng, upright=upright)
                sim.set_state(T_w, sim.home + CAMERA_SWAY_AMPLITUDE * rng.uniform(-1, 1, 6))
                frame = sim.render(rng)
                mask = np.isin(frame.geom_ids, sim.geom_ids)
                T_gt = invert(frame.T_world_cam) @ T_w
                for i in range(P):
                    for j in range(R):
                        dp = rng.uniform(pe[i], pe[i + 1])
                        dr = rng.uniform(re[j], re[j + 1])
                        r = reg.register(frame, mask, perturb_seed(T_gt, dp, dr, rng))
                        records.append(
                            {"object": name, "mode": "seeded", "pos_bin": i, "rot_bin": j, "pos_err_m": dp,
                             "rot_err_deg": float(np.rad2deg(dr)), "ms": r.ms, "upright": upright,
                             "reason": r.reason, **_judge(r, T_gt, sym)}
                        )
                if v < cold_trials:
                    r = reg.register(frame, mask, None)
                    records.append(
                        {"object": name, "mode": "cold", "ms": r.ms, "upright": upright, "reason": r.reason,
                         **_judge(r, T_gt, sym)}
                    )
        finally:
            sim.close()
        per_obj[name] = _tabulate([g for g in records if g["object"] == name], P, R)
        log.info(
            "registration model: %s done in %.0f s (seeded %.2f, cold %.2f)",
            name,
            time.perf_counter() - t_obj,
            np.mean(per_obj[name]["seeded_rate"]),
            per_obj[name]["cold_rate"],
        )
    wall = time.perf_counter() - t_start
    return {
        "objects": per_obj,
        "default": _tabulate(records, P, R),
        "trials": records,
        "seeded_trials": trials,
        "cold_trials": cold_trials,
        "seed": seed,
        "pos_edges_m": pe.tolist(),
        "rot_edges_deg": [float(x) for x in rot_edges_deg],
        "seeded_hypotheses": cfg.registration.seeded_hypotheses,
        "cold_hypotheses": cfg.registration.cold_hypotheses + cfg.registration.cold_upright_yaws,
        "width": width,
        "height": height,
        "machine": machine,
        "mujoco_gl": os.environ.get("MUJOCO_GL", ""),
        "wall_s": wall,
    }


def _tabulate(records: list[dict], P: int, R: int) -> dict:
    """Counts, rates and latency quantiles of one object's (or all) attempt records."""
    n = np.zeros((P, R), int)
    k = np.zeros((P, R), int)
    rej = np.zeros((P, R), int)
    for g in records:
        if g["mode"] == "seeded":
            i, j = g["pos_bin"], g["rot_bin"]
            n[i, j] += 1
            k[i, j] += g["success"]
            rej[i, j] += not g["ok"]
    cold = [g for g in records if g["mode"] == "cold"]
    cn, ck = len(cold), sum(g["success"] for g in cold)
    return {
        "seeded_n": n.tolist(),
        "seeded_k": k.tolist(),
        "seeded_rate": np.round(k / np.maximum(n, 1), 3).tolist(),
        "seeded_rejected": rej.tolist(),
        "seeded_latency_s": _quantiles([g["ms"] / 1e3 for g in records if g["mode"] == "seeded"]),
        "cold_n": cn,
        "cold_k": int(ck),
        "cold_rate": round(ck / max(cn, 1), 3),
        "cold_rejected": int(sum(not g["ok"] for g in cold)),
        "cold_latency_s": _quantiles([g["ms"] / 1e3 for g in cold]),
    }


# ====================================================================== TOML


def _f(x: float) -> str:
    return f"{x:.4g}"


def _rows(name: str, rows, fmt, labels: Sequence[str]) -> str:
    body = "".join(f"  [{', '.join(fmt(x) for x in r)}],  # {lab}\n" for r, lab in zip(rows, labels))
    return f"{name} = [\n{body}]\n"


def registration_model_toml(meas: dict, command: str) -> str:
    """The text of ``registration_model.toml`` for a :func:`measure_registration_model` result."""
    today = datetime.date.today().isoformat()
    pe, rd = meas["pos_edges_m"], meas["rot_edges_deg"]
    pos_labels = [f"seed position error {100 * a:g}-{100 * b:g} cm" for a, b in zip(pe[:-1], pe[1:])]
    rot_hdr = ", ".join(f"{a:g}-{b:g} deg" for a, b in zip(rd[:-1], rd[1:]))
    objs = list(meas["objects"])
    src = (
        f"{command} ({today}; objects {', '.join(objs)}; {meas['seeded_trials']} seeded trials per object "
        f"and bin, {meas['cold_trials']} cold trials per object; wall {meas['wall_s']:.0f} s)"
    )
    cond = (
        f"IcpRegistrar on rendered depth + segmentation mask of the wrist camera, "
        f"{meas['width']}x{meas['height']}, depth noise as camera.toml, "
        f"MUJOCO_GL={meas['mujoco_gl'] or 'default'}; {meas['seeded_hypotheses']} seeded / "
        f"{meas['cold_hypotheses']} cold hypotheses; views half upright on the table, half arbitrary up to "
        f"8 cm above it, camera swayed about home; seed = truth moved by a uniform-in-bin distance along a "
        f"random direction and turned by a uniform-in-bin angle about a random axis (camera frame); "
        f"seed {meas['seed']}"
    )
    out = [
        "# Re-registration model: success rate and latency of the rendered registration, per object.",
        "# MEASURED, do not edit by hand.  Rewritten by",
        "#   python -m karl.perception.registration_model --measure",
        "# Schema and sampler: karl/perception/registration_model.py.  Seeded tables are rows = seed",
        "# position-error bins (pos_edges_m), columns = seed rotation-error bins (rot_edges_deg); past the",
        "# last edge the last bin applies.  Success: pose returned, translation error <= success_pos_m and",
        "# symmetry-aware rotation error <= success_rot_deg.  *_rejected: failures that returned no pose.",
        "# Latencies (s) at latency_quantiles: wall time of IcpRegistrar.register on the machine below.",
        "version = 1",
        f"source = {json.dumps(src)}",
        f"machine = {json.dumps(meas['machine'])}",
        f"conditions = {json.dumps(cond)}",
        f"success_pos_m = {SUCCESS_POS_M}",
        f"success_rot_deg = {SUCCESS_ROT_DEG}",
        f"pos_edges_m = [{', '.join(_f(x) for x in pe)}]",
        f"rot_edges_deg = [{', '.join(_f(x) for x in rd)}]",
        f"latency_quantiles = [{', '.join(_f(x) for x in LATENCY_QUANTILES)}]",
        "",
    ]
    tables = [(DEFAULT_TABLE, meas["default"], "pooled over the measured objects; used for any other object")]
    tables += [(n, meas["objects"][n], None) for n in objs]
    for name, t, note in tables:
        out.append(f"[object.{json.dumps(name) if ' ' in name else name}]" + (f"  # {note}" if note else ""))
        out.append(f"# columns: seed rotation error {rot_hdr}")
        for key, fmt in (("seeded_n", str), ("seeded_k", str), ("seeded_rate", lambda x: f"{x:.3f}"),
                         ("seeded_rejected", str)):
            out.append(_rows(key, t[key], fmt, pos_labels).rstrip("\n"))
        out.append(f"seeded_latency_s = [{', '.join(_f(x) for x in t['seeded_latency_s'])}]")
        out.append(f"cold_n = {t['cold_n']}")
        out.append(f"cold_k = {t['cold_k']}")
        out.append(f"cold_rate = {t['cold_rate']:.3f}")
        out.append(f"cold_rejected = {t['cold_rejected']}")
        out.append(f"cold_latency_s = [{', '.join(_f(x) for x in t['cold_latency_s'])}]")
        out.append("")
    return "\n".join(out)


def write_registration_model(meas: dict, command: str, path: Path | None = None) -> Path:
    """Write ``registration_model.toml`` (built-in path by default) and validate it by loading."""
    path = Path(path or builtin_path("registration_model"))
    path.write_text(registration_model_toml(meas, command))
    load_registration_model.cache_clear()
    load_registration_model(path)
    return path


def format_table(model: RegistrationModel) -> str:
    """Markdown table of the seeded and cold success rates (with Wilson 95% intervals) and latencies."""
    pe, rd = model.pos_edges_m, model.rot_edges_deg
    cols = [f"{a:g}–{b:g}°" for a, b in zip(rd[:-1], rd[1:])]
    q = list(model.latency_quantiles)
    im, i9 = q.index(0.5) if 0.5 in q else None, q.index(0.9) if 0.9 in q else None
    lines = []
    names = [n for n in model.object if n != DEFAULT_TABLE] + [DEFAULT_TABLE]
    for name in names:
        t = model.object[name]
        lines.append(f"**{name}**" + (" (pooled)" if name == DEFAULT_TABLE else ""))
        lines.append("")
        lines.append("| seed position error | " + " | ".join(cols) + " |")
        lines.append("| --- |" + " --- |" * len(cols))
        for i, (a, b) in enumerate(zip(pe[:-1], pe[1:])):
            cells = []
            for j in range(len(cols)):
                k, n = t.seeded_k[i][j], t.seeded_n[i][j]
                lo, hi = wilson_interval(k, n)
                cells.append(f"{100 * k / n:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]")
            lines.append(f"| {100 * a:g}–{100 * b:g} cm | " + " | ".join(cells) + " |")
        lo, hi = wilson_interval(t.cold_k, t.cold_n)
        lat = ""
        if im is not None and i9 is not None:
            lat = (
                f"; latency median / p90: seeded {1e3 * t.seeded_latency_s[im]:.0f} / "
                f"{1e3 * t.seeded_latency_s[i9]:.0f} ms, cold {1e3 * t.cold_latency_s[im]:.0f} / "
                f"{1e3 * t.cold_latency_s[i9]:.0f} ms"
            )
        lines.append("")
        lines.append(
            f"cold: {100 * t.cold_k / t.cold_n:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}] of {t.cold_n}"
            f"{lat}; seeded trials per bin: {t.seeded_n[0][0]}"
        )
        lines.append("")
    return "\n".join(lines)


# ====================================================================== entry point


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m karl.perception.registration_model", description=__doc__.split("\n")[0]
    )
    ap.add_argument(
        "--measure", action="store_true", help="run the measurement (else print the shipped table)"
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--trials", type=int, default=DEFAULT_SEEDED_TRIALS, help="seeded trials per object and bin"
    )
    ap.add_argument("--cold-trials", type=int, default=DEFAULT_COLD_TRIALS, help="cold trials per object")
    ap.add_argument("--objects", nargs="*", default=None, help="default: %s" % ", ".join(MEASURED_OBJECTS))
    ap.add_argument("--dry-run", action="store_true", help="measure and print only, do not write the TOML")
    ap.add_argument("--json", type=Path, default=None, help="also write every attempt's record here")
    a = ap.parse_args(argv)
    if not a.measure:
        print(format_table(load_registration_model()))
        return 0
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    meas = measure_registration_model(
        a.objects or None, a.trials, a.seed, cold_trials=a.cold_trials
    )
    cmd = (
        f"python -m karl.perception.registration_model --measure --seed {a.seed} --trials {a.trials} "
        f"--cold-trials {a.cold_trials}"
    )
    if a.objects:
        cmd += " --objects " + " ".join(repr(o) for o in a.objects)
    if a.json:
        a.json.write_text(json.dumps(meas, indent=1))
    summary = {k: v for k, v in meas.items() if k != "trials"}
    print(json.dumps(summary, indent=1))
    if not a.dry_run:
        path = write_registration_model(meas, cmd)
        print(f"wrote {path}")
        print(format_table(load_registration_model(path)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
