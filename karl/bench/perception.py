"""``karl bench perception``: latency and accuracy of the rendered perception at 320×240.

Both mask sources are measured in one run (same trajectories, same noise): ``sensor``, the
default, takes the target's mask from the depth and the robot model
(:mod:`karl.perception.depth_segmentation`); ``gt`` from the renderer's segmentation.  The
segmentation also scores the sensor mask (IoU against the object's pixels with depth), and
"in view" is always judged on it.  Everything is measured in one run so the perception's own
share is visible beside MuJoCo's render time:

* per frame (tracked frames): MuJoCo depth + segmentation render, the simulated sensor's depth
  noise, the mask stage and frame-to-frame tracking; their sum excluding the sensor noise is the
  30 Hz budget (≤ 33 ms median).  Wall times grow when other processes share the cores, so the
  mask and tracking stages also report this thread's CPU time (``*_cpu_*``);
* registration alone: seeded (≤ 60 hypotheses, prior = truth + EKF-like error) ≤ 200 ms and cold
  ≤ 2 s, with success = ADD-S < 10% of the diameter (cold ≥ 90%);
* accuracy on scripted trajectories of every motion pattern (camera static at home or slowly
  moving): translation, symmetry-aware rotation, ADD-S, the fraction of in-view frames with a pose;
  targets (objects ≤ 5 cm/s): median ≤ 5 mm, ≤ 5°, kept ≥ 95%;
* the oracle's batched cost per env, and the cost of one call of the re-registration sampler
  (:mod:`karl.perception.registration_model`) for 1024 envs.

The result is a JSON-able dict; ``targets`` lists every target with its measured value.
"""

from __future__ import annotations

import os
import platform
import time

import numpy as np

from karl.geometry import make_T, random_quat


def _median(xs) -> float:
    xs = [x for x in xs if np.isfinite(x)]
    return float(np.median(xs)) if xs else float("nan")


def _pct(xs, q) -> float:
    xs = [x for x in xs if np.isfinite(x)]
    return float(np.percentile(xs, q)) if xs else float("nan")


def _oracle_cost(n_envs: int, seed: int) -> float:
    from karl.perception.oracle import oracle_observe

    rng = np.random.default_rng(seed)
    T_obj = make_T(rng.uniform(-0.2, 0.2, (n_envs, 3)) + [0.55, 0, 0.05], random_quat(rng, n_envs))
    T_cam = make_T(np.tile([0.47, 0, 0.53], (n_envs, 1)), np.tile(np.diag([1.0, -1.0, -1.0]), (n_envs, 1, 1)))
    kp = rng.uniform(-0.03, 0.03, (9, 3))
    oracle_observe(T_obj, T_cam, rng, keypoints_obj=kp)
    t0 = time.perf_counter()
    reps = 20
    for _ in range(reps):
        oracle_observe(T_obj, T_cam, rng, keypoints_obj=kp)
    return (time.perf_counter() - t0) / reps / n_envs * 1e6


def _reregistration_cost(n_envs: int, seed: int) -> float:
    """µs per call of the re-registration sampler for ``n_envs`` envs (the shipped table)."""
    from karl.perception.registration_model import load_registration_model

    m = load_registration_model()
    rng = np.random.default_rng(seed)
    obj = rng.integers(0, len(m.names), n_envs).astype(np.int32)
    seeded = rng.random(n_envs) < 0.5
    pos, rot, u = rng.uniform(0, 0.3, n_envs), rng.uniform(0, 1.2, n_envs), rng.random(n_envs)
    m.sample(obj, seeded, pos, rot, u)
    reps = 200
    t0 = time.perf_counter()
    for _ in range(reps):
        m.sample(obj, seeded, pos, rot, u)
    return (time.perf_counter() - t0) / reps * 1e6


def _measure_mask(
    mask: str,
    objects: tuple[str, ...],
    patterns: tuple[str, ...],
    seed: int,
    frames: int,
    cold_trials: int,
    seeded_trials: int,
) -> dict:
    """Latency, accuracy and registration figures of the rendered perception with one mask source."""
    from karl.perception.config import load_perception_config
    from karl.perception.evaluate import (
        PATTERNS,
        SLOW_PATTERNS,
        PerceptionSim,
        load_object,
        registration_trials,
        run_trajectory,
        summarise,
        summarise_trials,
    )
    from karl.perception.rendered import TRACKED

    cfg = load_perception_config()
    accuracy: dict = {}
    registration: dict = {}
    all_logs = []
    slow_logs: dict[str, list] = {}
    rgb_ms = []
    for i, name in enumerate(objects):
        sim = PerceptionSim(load_object(name))
        try:
            for _ in range(5):
                t0 = time.perf_counter()
                sim.camera.render_rgb(sim.data)
                rgb_ms.append((time.perf_counter() - t0) * 1e3)
            for j, p in enumerate(patterns):
                logs = run_trajectory(
                    sim, PATTERNS[p], n_frames=frames, seed=seed + 1000 * i + j, cfg=cfg, mask=mask
                )
                accuracy.setdefault(p, {})[name] = summarise(logs, sim.obj.diameter)
                all_logs += logs
                if p in SLOW_PATTERNS:
                    slow_logs.setdefault(name, []).extend(logs)
            cold = registration_trials(sim, cold_trials, seed + 7 + i, seeded=False, cfg=cfg, mask=mask)
            seeded = registration_trials(sim, seeded_trials, seed + 11 + i, seeded=True, cfg=cfg, mask=mask)
            registration[name] = {
                "cold": summarise_trials(cold),
                "seeded": summarise_trials(seeded),
                "_cold_ms": [t["ms"] for t in cold],
                "_seeded_ms": [t["ms"] for t in seeded],
            }
        finally:
            sim.close()
    diam = {n: load_object(n).diameter for n in objects}
    slow = {n: summarise(lg, diam[n]) for n, lg in slow_logs.items()}
    slow_all = [g for lg in slow_logs.values() for g in lg]
    slow_posed = [g for g in slow_all if g.in_view and np.isfinite(g.t_err)]
    slow_in_view = [g for g in slow_all if g.in_view]
    tracked = [g for g in all_logs if g.status == TRACKED]
    frame_ms = [g.render_ms + g.mask_ms + g.pose_ms for g in tracked]
    cold_ms = [x for r in registration.values() for x in r.pop("_cold_ms")]
    seeded_ms = [x for r in registration.values() for x in r.pop("_seeded_ms")]
    latency = {
        "render_depth_seg_median": _median([g.render_ms for g in all_logs]),
        "sensor_noise_median": _median([g.noise_ms for g in all_logs]),
        "mask_median": _median([g.mask_ms for g in all_logs]),
        "mask_cpu_median": _median([g.mask_cpu_ms for g in all_logs]),
        "track_median": _median([g.pose_ms for g in tracked]),
        "track_cpu_median": _median([g.pose_cpu_ms for g in tracked]),
        "frame_median": _median(frame_ms),
        "frame_p95": _pct(frame_ms, 95),
        "perception_share_median": _median([g.mask_ms + g.pose_ms for g in tracked]),
        "perception_share_cpu_median": _median([g.mask_cpu_ms + g.pose_cpu_ms for g in tracked]),
        "seeded_registration_median": _median(seeded_ms),
        "seeded_registration_p95": _pct(seeded_ms, 95),
        "cold_registration_median": _median(cold_ms),
        "cold_registration_p95": _pct(cold_ms, 95),
        "render_rgb_median": _median(rgb_ms),
    }
    return {
        "mask": mask,
        "latency_ms": latency,
        "accuracy": accuracy,
        "slow_motion": {
            "all": {
                "t_err_median_mm": _median([g.t_err for g in slow_posed]) * 1e3,
                "r_err_median_deg": _median([g.r_err_deg for g in slow_posed]),
                "add_s_median_mm": _median([g.add_s for g in slow_posed]) * 1e3,
                "kept_fraction": len(slow_posed) / max(len(slow_in_view), 1),
                "in_view_frames": len(slow_in_view),
                "mask_iou_median": _median([g.mask_iou for g in slow_in_view]),
                "mask_iou_p10": _pct([g.mask_iou for g in slow_in_view], 10),
                "posed_out_of_view": int(sum(not g.in_view and np.isfinite(g.t_err) for g in slow_all)),
            },
            **slow,
        },
        "all_patterns": {
            "mask_iou_median": _median([g.mask_iou for g in all_logs if g.in_view]),
            "kept_fraction": sum(g.in_view and np.isfinite(g.t_err) for g in all_logs)
            / max(sum(g.in_view for g in all_logs), 1),
            "posed_out_of_view": int(sum(not g.in_view and np.isfinite(g.t_err) for g in all_logs)),
        },
        "registration": registration,
        "cold_success_rate": float(np.mean([r["cold"]["success_rate"] for r in registration.values()])),
        "seeded_success_rate": float(np.mean([r["seeded"]["success_rate"] for r in registration.values()])),
        "seeded_hypotheses": max(r["seeded"]["n_hypotheses"] for r in registration.values()),
    }


def _targets(res: dict) -> dict:
    """The issue's targets against one mask source's figures."""

    def target(value, limit, op):
        return {
            "measured": value,
            "target": f"{op} {limit}",
            "ok": bool(value <= limit if op == "<=" else value >= limit),
        }

    slow, lat = res["slow_motion"]["all"], res["latency_ms"]
    return {
        "slow_t_err_median_mm": target(slow["t_err_median_mm"], 5.0, "<="),
        "slow_r_err_median_deg": target(slow["r_err_median_deg"], 5.0, "<="),
        "slow_kept_fraction": target(slow["kept_fraction"], 0.95, ">="),
        "cold_success_rate": target(res["cold_success_rate"], 0.90, ">="),
        "frame_ms_median": target(lat["frame_median"], 33.0, "<="),
        "seeded_registration_ms_median": target(lat["seeded_registration_median"], 200.0, "<="),
        "seeded_hypotheses": target(res["seeded_hypotheses"], 60, "<="),
        "cold_registration_ms_median": target(lat["cold_registration_median"], 2000.0, "<="),
    }


def bench_perception(
    seed: int = 0,
    frames: int = 120,
    *,
    objects: tuple[str, ...] | None = None,
    patterns: tuple[str, ...] | None = None,
    cold_trials: int = 20,
    seeded_trials: int = 20,
    mask: str = "sensor",
    compare: bool = True,
) -> dict:
    """Benchmark the rendered perception (see the module docstring).

    Args:
        seed: seeds trajectories, noise and trials.
        frames: frames per scripted trajectory (at the camera's 30 Hz).
        objects: object names (default: registry objects when installed, else primitives).
        patterns: scripted patterns (default all of :data:`karl.perception.evaluate.PATTERNS`).
        cold_trials, seeded_trials: registration-only trials per object.
        mask: the mask source the top-level figures and targets describe: ``sensor`` (depth and
            robot model) or ``gt`` (the renderer's segmentation).
        compare: also measure the other source in the same run (``masks``, ``comparison``).
    Returns:
        JSON-able dict with ``config``, the primary source's ``latency_ms``, ``accuracy``,
        ``slow_motion``, ``registration`` and ``targets``; ``masks`` (every source measured) and
        ``comparison`` (sensor vs ground truth side by side, ratios sensor / gt); ``oracle``.
    """
    from karl.errors import UnknownNameError
    from karl.perception.calibration import available_objects
    from karl.perception.config import load_perception_config
    from karl.perception.evaluate import PATTERNS
    from karl.perception.rendered import MASK_SOURCES
    from karl.sim.config import load_camera_config

    if mask not in MASK_SOURCES:
        raise UnknownNameError("mask source", mask, MASK_SOURCES)
    cfg = load_perception_config()
    cam = load_camera_config()
    objects = tuple(objects) if objects else available_objects()
    patterns = tuple(patterns) if patterns else tuple(PATTERNS)
    t_start = time.perf_counter()
    order = [mask] + ([m for m in MASK_SOURCES if m != mask] if compare else [])
    masks = {m: _measure_mask(m, objects, patterns, seed, frames, cold_trials, seeded_trials) for m in order}
    for m in masks.values():
        m["targets"] = _targets(m)
    primary = masks[mask]
    out = {
        "config": {
            "seed": seed,
            "frames": frames,
            "objects": list(objects),
            "patterns": list(patterns),
            "mask": mask,
            "masks_measured": order,
            "width": cam.width,
            "height": cam.height,
            "rate_hz": cam.rate_hz,
            "depth_noise": cam.depth_noise.enabled,
            "mujoco_gl": os.environ.get("MUJOCO_GL", ""),
            "cold_hypotheses": cfg.registration.cold_hypotheses + cfg.registration.cold_upright_yaws,
            "seeded_hypotheses": cfg.registration.seeded_hypotheses,
            "cpu": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(),
            "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        },
        **{k: primary[k] for k in ("latency_ms", "accuracy", "slow_motion", "registration", "targets")},
        "seeded_success_rate": primary["seeded_success_rate"],
        "masks": masks,
    }
    if set(MASK_SOURCES) <= set(masks):
        out["comparison"] = _comparison(masks["sensor"], masks["gt"])
    out["oracle"] = {"us_per_env_1024": _oracle_cost(1024, seed)}
    out["reregistration_model"] = {"us_per_call_1024": _reregistration_cost(1024, seed)}
    out["load_average_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    out["wall_s"] = time.perf_counter() - t_start
    return out


def _comparison(sensor: dict, gt: dict) -> dict:
    """Sensor-mask vs ground-truth-mask figures side by side (ratio = sensor / gt)."""
    rows = {
        "slow_t_err_median_mm": ("slow_motion", "all", "t_err_median_mm"),
        "slow_r_err_median_deg": ("slow_motion", "all", "r_err_median_deg"),
        "slow_kept_fraction": ("slow_motion", "all", "kept_fraction"),
        "slow_mask_iou_median": ("slow_motion", "all", "mask_iou_median"),
        "all_mask_iou_median": ("all_patterns", "mask_iou_median"),
        "all_kept_fraction": ("all_patterns", "kept_fraction"),
        "frame_ms_median": ("latency_ms", "frame_median"),
        "mask_ms_median": ("latency_ms", "mask_median"),
        "mask_cpu_ms_median": ("latency_ms", "mask_cpu_median"),
        "perception_share_cpu_ms_median": ("latency_ms", "perception_share_cpu_median"),
        "cold_success_rate": ("cold_success_rate",),
        "seeded_success_rate": ("seeded_success_rate",),
    }

    def get(d, path):
        for k in path:
            d = d[k]
        return d

    out = {}
    for name, path in rows.items():
        s, g = get(sensor, path), get(gt, path)
        out[name] = {"sensor": s, "gt": g, "ratio": (s / g) if g else float("nan")}
    return out
