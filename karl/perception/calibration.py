"""Measure the rendered pipeline's pose-error statistics and store them as the oracle's noise.

Runs :class:`~karl.perception.rendered.RenderedPerception` (cold registration, tracking, seeded
re-registration after losses) on every scripted pattern of :mod:`karl.perception.evaluate` for a
few objects, collects the camera-frame errors ``δp = t_est − t_gt`` and ``δθ = log(R_est (R_gt S)ᵀ)``
(closest symmetric equivalent) of every frame with a pose, drops gross failures
(ADD-S ≥ 10% of the diameter, counted separately) and turned poses (rotation error > 15°: a
near-symmetric object settled on another angle, counted as outliers), fits a Gaussian core with an
AR(1) coefficient to the rest, and writes the ``[oracle]`` table of ``karl/config/perception.toml``:

    python -m karl.perception.calibration            # measure and rewrite [oracle]
    python -m karl.perception.calibration --dry-run  # measure and print only
    python -m karl.perception.calibration --mask gt --dry-run --json stats.json  # ground-truth mask

The mask comes from the sensor data by default (``--mask sensor``: depth with the table plane and
the robot model removed, :mod:`karl.perception.depth_segmentation`), as in ``karl run``;
``--mask gt`` measures the pipeline on the renderer's segmentation instead, for comparison.
"""

from __future__ import annotations

import argparse
import datetime
import json
import logging
import re
from pathlib import Path

import numpy as np

from karl.config.schema import builtin_path
from karl.perception.config import load_perception_config
from karl.perception.evaluate import PATTERNS, FrameLog, PerceptionSim, load_object, run_trajectory

log = logging.getLogger(__name__)

#: A frame whose rotation error exceeds this (deg) is an outlier (a turned, still well-fitting pose).
TURNED_DEG = 15.0

#: Objects measured by default: registry objects when they are installed, else primitives.
DEFAULT_OBJECTS = ("coffee cup", "milk carton", "cylinder")
FALLBACK_OBJECTS = ("box", "cylinder")


def available_objects(names: tuple[str, ...] = DEFAULT_OBJECTS) -> tuple[str, ...]:
    """The subset of ``names`` that loads; the primitives when none does."""
    from karl.errors import KarlError

    ok = []
    for n in names:
        try:
            load_object(n)
            ok.append(n)
        except KarlError:
            continue
    return tuple(ok) if any(n not in ("box", "cylinder", "sphere") for n in ok) else FALLBACK_OBJECTS


def _lag1(runs: list[np.ndarray]) -> float:
    """Lag-1 autocorrelation pooled over runs of consecutive errors (each (T, 6), centred per run)."""
    num = den = 0.0
    for e in runs:
        if len(e) < 3:
            continue
        c = e - e.mean(0)
        num += float((c[1:] * c[:-1]).sum())
        den += float((c * c).sum())
    return num / den if den > 0 else 0.0


def error_statistics(runs: list[tuple[list[FrameLog], float]]) -> dict:
    """Oracle statistics from per-run frame logs ``(logs, diameter)`` (JSON-able dict)."""
    errs, seq, n_in_view, n_posed, n_gross = [], [], 0, 0, 0
    for logs, diam in runs:
        cur: list[np.ndarray] = []
        for g in logs:
            n_in_view += g.in_view
            ok = g.in_view and np.isfinite(g.t_err)
            if ok:
                n_posed += 1
                if g.add_s >= 0.1 * diam:
                    n_gross += 1
                    ok = False
            if ok:
                e = np.asarray(g.err_cam, float)
                errs.append(e)
                cur.append(e)
            elif cur:
                seq.append(np.asarray(cur))
                cur = []
        if cur:
            seq.append(np.asarray(cur))
    if not errs:
        raise RuntimeError("calibration produced no pose estimate")
    E = np.asarray(errs)
    # A near-symmetric object (a cup whose handle is hidden) now and then settles on a turned pose
    # that still fits the depth: such frames (rotation error > TURNED_DEG) are counted as outliers
    # rather than inflating the Gaussian core
    outlier = np.linalg.norm(E[:, 3:], axis=1) > np.deg2rad(TURNED_DEG)
    core = E[~outlier] if (~outlier).sum() >= 2 else E
    bias = core[:, :3].mean(0)
    sig_p = core[:, :3].std(0)
    sig_r = core[:, 3:].std(0)
    core_seq = []
    k = 0
    for run in seq:
        o = outlier[k : k + len(run)]
        k += len(run)
        core_seq.append(run[~o])
    return {
        "n_frames": len(E),
        "pos_bias_cam": bias.tolist(),
        "pos_sigma_cam": sig_p.tolist(),
        "rot_sigma_deg": np.rad2deg(sig_r).tolist(),
        "rho": float(np.clip(_lag1(core_seq), 0.0, 0.99)),
        "outlier_fraction": float(outlier.mean()),
        # isotropic RMS of all (non-gross) frames, outliers included: what an EKF should assume
        "pos_sigma_world": float(np.sqrt(np.mean(E[:, :3] ** 2))),
        "rot_sigma_world_deg": float(np.rad2deg(np.sqrt(np.mean(E[:, 3:] ** 2)))),
        "kept_fraction": float(n_posed / max(n_in_view, 1)),
        "gross_failure_fraction": float(n_gross / max(n_posed, 1)),
    }


def measure(
    *,
    seed: int = 0,
    frames: int = 120,
    objects: tuple[str, ...] | None = None,
    patterns: tuple[str, ...] | None = None,
    mask: str = "sensor",
) -> dict:
    """Run the scripted patterns with the mask from ``mask`` (``sensor`` or ``gt``) and return
    :func:`error_statistics` plus what was run."""
    cfg = load_perception_config()
    objects = objects or available_objects()
    patterns = patterns or tuple(PATTERNS)
    runs = []
    for i, name in enumerate(objects):
        sim = PerceptionSim(load_object(name))
        try:
            for j, p in enumerate(patterns):
                logs = run_trajectory(
                    sim, PATTERNS[p], n_frames=frames, seed=seed + 1000 * i + j, cfg=cfg, mask=mask
                )
                runs.append((logs, sim.obj.diameter))
                log.info("calibration: %s / %s done", name, p)
        finally:
            sim.close()
    stats = error_statistics(runs)
    stats.update(objects=list(objects), patterns=list(patterns), frames=frames, seed=seed, mask=mask)
    return stats


def _fmt(v) -> str:
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


ORACLE_KEYS = (
    "source",
    "n_frames",
    "pos_bias_cam",
    "pos_sigma_cam",
    "rot_sigma_deg",
    "rho",
    "outlier_fraction",
    "pos_sigma_world",
    "rot_sigma_world_deg",
    "kept_fraction",
)


def oracle_table(stats: dict, command: str) -> str:
    """The ``[oracle]`` TOML table for ``stats``."""
    today = datetime.date.today().isoformat()
    src = (
        f"{command} ({today}; objects {', '.join(stats['objects'])}; {len(stats['patterns'])} patterns x "
        f"{stats['frames']} frames; excluded: gross failures {stats['gross_failure_fraction']:.3f}, "
        f"turned poses {stats['outlier_fraction']:.3f})"
    )
    vals = dict(stats, source=src)
    return "[oracle]\n" + "".join(f"{k} = {_fmt(vals[k])}\n" for k in ORACLE_KEYS)


def write_oracle(stats: dict, command: str, path: Path | None = None) -> Path:
    """Replace the ``[oracle]`` table of ``perception.toml`` (the rest of the file is kept)."""
    path = Path(path or builtin_path("perception"))
    text = path.read_text()
    m = re.search(r"^\[oracle\]\s*$", text, flags=re.MULTILINE)
    if m is None:
        raise RuntimeError(f"{path}: no [oracle] table")
    nxt = re.search(r"^\[", text[m.end() :], flags=re.MULTILINE)
    end = m.end() + nxt.start() if nxt else len(text)
    path.write_text(text[: m.start()] + oracle_table(stats, command) + text[end:])
    load_perception_config.cache_clear()
    load_perception_config(path)  # validate what was written
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m karl.perception.calibration", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=120, help="frames per scripted trajectory")
    ap.add_argument(
        "--objects", nargs="*", default=None, help="object names (default: %s)" % ", ".join(DEFAULT_OBJECTS)
    )
    ap.add_argument("--mask", choices=("sensor", "gt"), default="sensor", help="mask source (default sensor)")
    ap.add_argument("--dry-run", action="store_true", help="print the statistics, do not write the config")
    ap.add_argument("--json", type=Path, default=None, help="also write the statistics to this JSON file")
    a = ap.parse_args(argv)
    objects = tuple(a.objects) if a.objects else None
    stats = measure(seed=a.seed, frames=a.frames, objects=objects, mask=a.mask)
    cmd = f"python -m karl.perception.calibration --seed {a.seed} --frames {a.frames} --mask {a.mask}"
    if a.objects:
        cmd += " --objects " + " ".join(repr(o) for o in a.objects)
    stats["command"] = cmd
    print(json.dumps(stats, indent=2))
    if a.json is not None:
        a.json.write_text(json.dumps(stats, indent=2) + "\n")
    if not a.dry_run:
        print(f"wrote {write_oracle(stats, cmd)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
