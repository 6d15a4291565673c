"""Re-simulate failed evaluation episodes alone, with video and an event log (``--record-failures DIR``).

Every evaluation episode is keyed by ``(seed, row, episode number)`` (:mod:`karl.task.env`), so a
failed one can be run again by itself: a one-env :class:`~karl.task.env.BatchedEnv` with the cell's
settings starts that episode (``reset(..., episodes=[k])``) and the same controller drives it.  Per
failure this writes, under ``DIR/<cell>/``:

* ``ep<k>_<outcome>.mp4`` — the overview camera and the wrist camera side by side, one frame per
  control step;
* ``ep<k>_<outcome>.json`` — the event log, times in seconds from the episode start: view losses and
  returns of the mask, forced blackouts, re-registration attempts and recoveries, closures with the
  kinematic and physics verdicts, phase changes of the grasp event, the collision, the outcome; and
  whether the re-simulation ended with the recorded outcome (``reproduced``).

The re-simulation is the same episode, but a policy evaluated in a batch of 128 envs computes its
actions in a different floating-point order than in a batch of one; a chaotic episode can therefore
end differently, which ``reproduced`` reports rather than hides.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from karl.task.config import EnvConfig
from karl.task.env import BatchedEnv
from karl.task.grasp_event import PHASE_CLOSING, PHASE_NAMES, PHASE_OPEN, PHASE_REOPENING
from karl.task.outcomes import OUTCOME_NAMES, OUTCOME_SUCCESS


def failed_episodes(outcome_codes: np.ndarray, limit: int) -> list[tuple[int, str]]:
    """The first ``limit`` failed episodes (number, outcome name) of a result, in episode order."""
    bad = np.flatnonzero(np.asarray(outcome_codes) != OUTCOME_SUCCESS)[: max(0, limit)]
    return [(int(k), OUTCOME_NAMES[int(outcome_codes[k])]) for k in bad]


def cell_dir_name(*parts: str) -> str:
    """A file-system-safe folder name for a table cell (``"KARL · 15 cm/s"`` → ``KARL_15_cm_s``)."""
    return re.sub(r"[^A-Za-z0-9.+-]+", "_", "_".join(parts)).strip("_") or "cell"


def replay_episode(
    controller: Callable[[BatchedEnv, np.ndarray], np.ndarray],
    cfg: EnvConfig,
    *,
    seed: int,
    row: int,
    episode: int,
    video: Path | None = None,
    size: tuple[int, int] = (240, 320),
) -> dict[str, Any]:
    """Run episode ``episode`` of ``(seed, row)`` alone; returns its event log (module docstring).

    Args:
        controller: the method's controller ``(sim, obs) -> actions``.
        cfg: the cell's env settings (object, judge, method settings included).
        seed, row, episode: the episode's key, as in :func:`karl.eval.episodes.run_episodes`.
        video: MP4 path, or None for the event log alone.
        size: height, width (px) of each camera view.
    """
    sim = BatchedEnv(1, cfg, seed=seed, row=row)
    renderer = None
    frames: list[np.ndarray] = []
    events: list[dict[str, Any]] = []
    try:
        sim.reset(np.arange(1), episodes=np.array([episode]))
        if video is not None:
            from karl.pipeline.video import SceneRenderer

            renderer = SceneRenderer(sim.obj, cfg.scene, size=size)
        obs = sim._obs.copy()
        visible, phase, attempts, recoveries = True, 0, 0, 0
        n_logged = len(sim.closure_log)
        blackout_logged = False
        for k in range(cfg.max_steps):
            r = sim.step(controller(sim, obs))
            t = round((k + 1) * cfg.dt, 3)
            blackout = sim.blackout[0].tolist()  # known from the start, or once an approach triggers it
            if not blackout_logged and np.isfinite(blackout[0]):
                blackout_logged = True
                events.append({"t": round(blackout[0], 3), "event": "blackout", "until": round(blackout[1], 3)})
            if bool(sim.visible[0]) != visible:
                visible = bool(sim.visible[0])
                events.append({"t": t, "event": "mask back" if visible else "mask lost"})
            if int(sim.reacq.attempts[0]) > attempts:
                attempts = int(sim.reacq.attempts[0])
                events.append({"t": t, "event": "re-registration started", "attempt": attempts})
            if int(sim.reacq.recoveries[0]) > recoveries:
                recoveries = int(sim.reacq.recoveries[0])
                events.append({"t": t, "event": "re-registration succeeded"})
            was_closing = phase == PHASE_CLOSING
            if int(sim.phase[0]) != phase:
                phase = int(sim.phase[0])
                events.append({"t": t, "event": "closure started" if phase == PHASE_CLOSING
                               else f"grasp phase: {PHASE_NAMES[phase]}"})
            if sim.phys_judge is None and was_closing and phase != PHASE_CLOSING:
                # the kinematic judge logs no verdicts: read it off the end of closing (held, or reopening;
                # a closure cut short by the episode's end has none)
                held = bool(r.terminated[0]) and int(sim.outcome[0]) == OUTCOME_SUCCESS
                if held or phase != PHASE_OPEN:
                    events.append({"t": t, "event": "closure judged", "kinematic_ok": phase != PHASE_REOPENING,
                                   "physics_ok": None})
            judged = zip(sim.closure_log[n_logged:], sim.closure_details[n_logged:])
            for (_obj, _ep, kin_ok, phys_ok, reason), began in judged:
                events.append({"t": t, "event": "closure judged", "kinematic_ok": kin_ok, "physics_ok": phys_ok,
                               **({"reason": reason} if reason else {}), "began_s": began["t_start_s"],
                               "grasp_index": began["grasp_index"],
                               "start_dist_m": round(began["dist_true_m"], 4)})
            n_logged = len(sim.closure_log)
            if renderer is not None:
                frames.append(renderer.frame(sim.q[0], sim.motion.p_world_obj[0], sim.motion.q_world_obj[0],
                                             bool(sim.closed[0])))
            obs = r.obs.copy()
            if r.terminated[0] or r.truncated[0]:
                outcome = OUTCOME_NAMES[int(sim.outcome[0])]
                if bool(sim.collision[0]):
                    from karl.sim.collisions import COLLISION_KINDS

                    events.append({"t": t, "event": "collision", "touched": COLLISION_KINDS[int(sim.collision_kind[0])]})
                events.append({"t": t, "event": "outcome", "outcome": outcome})
                break
        else:  # pragma: no cover - the time limit ends every episode
            outcome = "running"
    finally:
        if renderer is not None:
            renderer.close()
        sim.close()
    if video is not None and frames:
        from karl.pipeline.video import write_mp4

        write_mp4(video, frames, fps=cfg.control_hz)
    return {"object": cfg.object, "seed": seed, "row": row, "episode": episode, "outcome": outcome,
            "episode_time_s": round(len(frames) * cfg.dt, 3) if frames else None, "events": events}


def record_cell_failures(
    out: Path,
    cell: str,
    controller: Callable[[BatchedEnv, np.ndarray], np.ndarray],
    cfg: EnvConfig,
    failures: list[tuple[int, str]],
    *,
    seed: int,
    row: int,
    video: bool = True,
) -> list[dict[str, Any]]:
    """Re-simulate ``failures`` (episode, recorded outcome) of one cell into ``out/<cell>/``."""
    folder = Path(out) / cell_dir_name(cell)
    folder.mkdir(parents=True, exist_ok=True)
    logs = []
    for episode, recorded in failures:
        stem = f"ep{episode}_{recorded}"
        log = replay_episode(controller, cfg, seed=seed, row=row, episode=episode,
                             video=folder / f"{stem}.mp4" if video else None)
        log.update({"cell": cell, "recorded_outcome": recorded, "reproduced": log["outcome"] == recorded})
        if video:
            log["video"] = f"{stem}.mp4"
        (folder / f"{stem}.json").write_text(json.dumps(log, indent=2))
        logs.append(log)
    return logs
