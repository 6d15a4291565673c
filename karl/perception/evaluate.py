"""Scripted evaluation of the rendered perception against ground truth.

Used by ``karl bench perception`` (:mod:`karl.bench.perception`) and by the oracle calibration
(:mod:`karl.perception.calibration`).  A :class:`PerceptionSim` holds one kinematic scene with
visuals and the wrist camera; :data:`PATTERNS` are scripted trajectories covering every motion
pattern of KARL §V (linear 3/5 cm/s, random rotations, fast 15 cm/s, disruptive spikes), each with
the camera static at the robot's home pose or slowly moving; :func:`run_trajectory` runs
:class:`~karl.perception.rendered.RenderedPerception` along one and logs per-frame errors and
timings; :func:`cold_trials` / :func:`seeded_trials` measure registration alone.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import mujoco
import numpy as np

from karl.geometry import invert, make_T, quat_to_mat, random_quat, rotvec_to_quat
from karl.objects.spec import ObjectSpec
from karl.perception.camera import WristCamera, object_geom_ids
from karl.perception.config import PerceptionConfig, load_perception_config
from karl.perception.metrics import (
    add_s,
    object_symmetry,
    rotation_error,
    rotation_error_vector,
    translation_error,
)
from karl.perception.camera import valid_depth
from karl.perception.depth_segmentation import DepthMaskTracker, RobotDepthRenderer, mask_iou
from karl.perception.mask import assess_mask
from karl.perception.registration import IcpRegistrar
from karl.perception.rendered import (
    REGISTERED_COLD,
    REGISTERED_SEEDED,
    TRACKED,
    RenderedPerception,
    build_perception,
)
from karl.sim.config import SceneConfig
from karl.sim.scene import build_scene

#: Amplitudes (rad) and frequency (Hz) of the "slowly moving camera": joint sinusoids about home.
CAMERA_SWAY_AMPLITUDE = np.array([0.06, 0.04, 0.04, 0.05, 0.05, 0.08])
CAMERA_SWAY_HZ = 0.15


@dataclass(frozen=True)
class ScriptedMotion:
    """A scripted object trajectory (m/s, deg/s, s)."""

    name: str
    description: str
    speed: float
    rot_speed_deg: float = 0.0
    camera_moving: bool = False
    rotation_period: float = 2.0
    spike_speed: float = 0.0
    spike_start: float = 0.0
    spike_duration: float = 0.0
    spike_return: float = 0.0
    """Seconds after the spike's start when an opposite spike brings the object back (0: none)."""


PATTERNS: dict[str, ScriptedMotion] = {
    m.name: m
    for m in (
        ScriptedMotion("linear_3", "straight line 3 cm/s, camera static at home", 0.03),
        ScriptedMotion(
            "linear_5_cam", "straight line 5 cm/s, camera slowly moving", 0.05, camera_moving=True
        ),
        ScriptedMotion(
            "random_5",
            "5 cm/s with random rotations (14.5 deg per 2 s), camera static",
            0.05,
            rot_speed_deg=7.25,
        ),
        ScriptedMotion(
            "random_5_cam",
            "5 cm/s with random rotations, camera slowly moving",
            0.05,
            rot_speed_deg=7.25,
            camera_moving=True,
        ),
        ScriptedMotion("fast_15", "straight line 15 cm/s, camera static", 0.15),
        ScriptedMotion(
            "fast_15_cam", "straight line 15 cm/s, camera slowly moving", 0.15, camera_moving=True
        ),
        ScriptedMotion(
            "disruptive",
            "3 cm/s; a 1.2 s spike at 60 cm/s out of the view, then one back; camera static",
            0.03,
            spike_speed=0.60,
            spike_start=0.6,
            spike_duration=1.2,
            spike_return=1.6,
        ),
    )
}

#: Patterns whose object speed is ≤ 5 cm/s (the accuracy targets apply to these).
SLOW_PATTERNS = tuple(n for n, m in PATTERNS.items() if m.speed <= 0.05 and m.spike_speed == 0)


def load_object(name: str, registry=None) -> ObjectSpec:
    """A primitive or a registry object (:func:`karl.objects.load_object`)."""
    from karl.objects import load_object as registry_load

    return registry_load(name, registry)


class PerceptionSim:
    """One kinematic scene with visuals, the wrist camera and ground truth.

    Args:
        obj: the object.
        scene: ``"simple"`` or ``"complex"``.
        noise: depth noise on/off (None: ``camera.toml``).
    """

    def __init__(self, obj: ObjectSpec, scene: str = "simple", *, noise: bool | None = None) -> None:
        self.obj = obj
        self.model, self.info = build_scene(
            obj, SceneConfig(object=obj.name, visual=True, scene=scene), mode="kinematic"
        )
        self.data = mujoco.MjData(self.model)
        self.data.qpos[:] = self.info.home_qpos
        self.camera = WristCamera(self.model, self.info.camera, noise=noise)
        self.geom_ids = object_geom_ids(self.model, self.info.object_body)
        self.home = self.data.qpos[self.info.arm_qpos_adr].copy()
        self._fk()

    def _fk(self) -> None:
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    def set_state(self, T_world_obj: np.ndarray, q_arm: np.ndarray | None = None, t: float = 0.0) -> None:
        from karl.geometry import mat_to_quat

        a = self.info.object_qpos_adr
        self.data.qpos[a : a + 3] = T_world_obj[:3, 3]
        self.data.qpos[a + 3 : a + 7] = mat_to_quat(T_world_obj[:3, :3])
        self.data.qpos[self.info.arm_qpos_adr] = self.home if q_arm is None else q_arm
        self.data.time = t
        self._fk()

    def T_world_cam(self) -> np.ndarray:
        return self.camera.T_world_cam(self.data)

    def view_centre(self) -> np.ndarray:
        """Where the home camera's optical axis meets the table top (world, m)."""
        self.set_state(np.eye(4))
        T = self.T_world_cam()
        c, z = T[:3, 3], T[:3, 2]
        return c + z * (-c[2] / z[2])

    def render(self, rng: np.random.Generator):
        return self.camera.render(self.data, rng=rng)

    def targets(self) -> dict[str, np.ndarray]:
        return {self.obj.name: self.geom_ids}

    def gt_mask(self, frame) -> np.ndarray:
        """(H, W) bool: the object's pixels in the frame's segmentation (ground truth)."""
        return np.isin(frame.geom_ids, self.geom_ids)

    def perception(
        self, mask: str = "sensor", cfg: PerceptionConfig | None = None, seed: int = 0
    ) -> RenderedPerception:
        """The rendered perception of this scene's object, its mask from ``mask`` (``sensor``/``gt``)."""
        return build_perception(
            self.obj, mask, camera=self.camera, data=self.data, object_geoms=self.geom_ids, cfg=cfg, seed=seed
        )

    def sensor_masks(self, cfg: PerceptionConfig | None = None, seed: int = 0) -> DepthMaskTracker:
        """A sensor-data mask tracker for this scene (the robot rendered from :attr:`data`)."""
        robot = RobotDepthRenderer(self.camera, self.data)
        return DepthMaskTracker(self.obj, robot, cfg=cfg, noise=self.camera.cfg.depth_noise, seed=seed)

    def close(self) -> None:
        self.camera.close()


def scripted_trajectory(
    sim: PerceptionSim, motion: ScriptedMotion, n_frames: int, dt: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Object poses (T, 4, 4) and arm joints (T, 6) for one scripted run.

    The object rests upright at a random yaw and moves along a random horizontal direction so
    that it crosses the home view's centre halfway through the run.
    """
    centre = sim.view_centre() + np.array([*rng.uniform(-0.03, 0.03, 2), 0.0])
    centre[2] = sim.obj.rest_height
    ang = rng.uniform(0, 2 * np.pi)
    direction = np.array([np.cos(ang), np.sin(ang), 0.0])
    v = np.tile(direction * motion.speed, (n_frames, 1))
    t = np.arange(n_frames) * dt
    if motion.spike_speed > 0:
        a2 = ang + rng.choice([-1, 1]) * np.pi / 2
        d2 = np.array([np.cos(a2), np.sin(a2), 0.0])
        spike = (t >= motion.spike_start) & (t < motion.spike_start + motion.spike_duration)
        v[spike] = d2 * motion.spike_speed
        if motion.spike_return > 0:
            t_back = motion.spike_start + motion.spike_return
            back = (t >= t_back) & (t < t_back + motion.spike_duration)
            v[back] = -d2 * motion.spike_speed
    p = np.cumsum(v * dt, axis=0)
    p = (
        p - p[0] + centre - direction * motion.speed * (n_frames * dt / 2)
        if motion.spike_speed > 0
        else (p - p[n_frames // 2] + centre)
    )
    R = np.empty((n_frames, 3, 3))
    R_cur = quat_to_mat(rotvec_to_quat(np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)])))
    omega = np.zeros(3)
    for k in range(n_frames):
        if motion.rot_speed_deg > 0 and (k == 0 or (t[k] % motion.rotation_period) < dt):
            axis = rng.standard_normal(3)
            omega = axis / np.linalg.norm(axis) * np.deg2rad(motion.rot_speed_deg)
        if k:
            R_cur = quat_to_mat(rotvec_to_quat(omega * dt)) @ R_cur
        R[k] = R_cur
    T_world_obj = make_T(p, R)
    q = np.tile(sim.home, (n_frames, 1))
    if motion.camera_moving:
        phase = rng.uniform(0, 2 * np.pi, 6)
        q = sim.home + CAMERA_SWAY_AMPLITUDE * np.sin(2 * np.pi * CAMERA_SWAY_HZ * t[:, None] + phase)
    return T_world_obj, q


@dataclass
class FrameLog:
    """Per-frame record of :func:`run_trajectory` (errors NaN when there is no pose).

    ``in_view`` is ground truth whatever the mask source: the object's segmentation has at least
    ``mask.min_pixels`` pixels with depth.  ``mask_iou`` compares the pipeline's mask with that
    segmentation's pixels with depth (1 for the ground-truth source; 0 when the object is in view
    and the pipeline has no mask).
    """

    k: int
    in_view: bool
    status: str
    reason: str | None
    track_lost: bool
    render_ms: float
    noise_ms: float
    mask_ms: float
    pose_ms: float
    t_err: float
    r_err_deg: float
    add_s: float
    err_cam: list  # (6,) δp (m), δθ (rad) camera frame
    fitness: float
    mask_iou: float = float("nan")
    mask_source: str = "gt"
    mask_cpu_ms: float = float("nan")
    pose_cpu_ms: float = float("nan")


def run_trajectory(
    sim: PerceptionSim,
    motion: ScriptedMotion,
    *,
    n_frames: int,
    seed: int,
    cfg: PerceptionConfig | None = None,
    rate_hz: float | None = None,
    mask: str = "sensor",
) -> list[FrameLog]:
    """Run the rendered perception along one scripted trajectory (starting with a cold
    registration), its mask from ``mask`` (``sensor``: depth and robot model; ``gt``: the
    renderer's segmentation)."""
    cfg = cfg or load_perception_config()
    rng = np.random.default_rng(seed)
    dt = 1.0 / (rate_hz or sim.camera.cfg.rate_hz)
    T_obj, q = scripted_trajectory(sim, motion, n_frames, dt, rng)
    per = sim.perception(mask, cfg, seed=seed)
    sym = object_symmetry(sim.obj)
    cloud = per.registrar.cloud
    logs = []
    started = False
    for k in range(n_frames):
        sim.set_state(T_obj[k], q[k], t=k * dt)
        frame = sim.render(rng)
        if not started:
            started = per.start(frame, sim.obj.name).ok
        step = per.step(frame)
        truth = sim.gt_mask(frame)
        in_view = assess_mask(frame, truth, cfg.mask)[2] is None
        ok = valid_depth(frame.depth)
        iou = mask_iou(None if step.mask is None else step.mask & ok, truth & ok) if in_view else float("nan")
        T_gt = invert(frame.T_world_cam) @ T_obj[k]
        if step.T_cam_obj is not None:
            te = float(translation_error(step.T_cam_obj, T_gt))
            re = float(np.rad2deg(rotation_error(step.T_cam_obj, T_gt, sym)))
            ad = add_s(step.T_cam_obj, T_gt, cloud)
            err = np.concatenate(
                [step.T_cam_obj[:3, 3] - T_gt[:3, 3], rotation_error_vector(step.T_cam_obj, T_gt, sym)]
            ).tolist()
        else:
            te = re = ad = float("nan")
            err = [float("nan")] * 6
        fit = step.results[-1].fitness if step.results else float("nan")
        logs.append(
            FrameLog(
                k,
                in_view,
                step.status,
                step.reason,
                step.track_lost,
                frame.render_ms,
                frame.noise_ms,
                step.mask_ms,
                step.pose_ms,
                te,
                re,
                ad,
                err,
                float(fit),
                iou,
                mask,
                step.mask_cpu_ms,
                step.pose_cpu_ms,
            )
        )
    return logs


def summarise(logs: list[FrameLog], diameter: float) -> dict:
    """Accuracy, kept fraction and latency of one or more runs (JSON-able)."""
    in_view = [g for g in logs if g.in_view]
    posed = [g for g in in_view if np.isfinite(g.t_err)]
    tracked = [g for g in logs if g.status == TRACKED]

    def med(xs):
        return float(np.median(xs)) if len(xs) else float("nan")

    def pct(xs, q):
        return float(np.percentile(xs, q)) if len(xs) else float("nan")

    te = [g.t_err for g in posed]
    re = [g.r_err_deg for g in posed]
    ad = [g.add_s for g in posed]
    iou = [g.mask_iou for g in in_view if np.isfinite(g.mask_iou)]
    frame_ms = [g.render_ms + g.mask_ms + g.pose_ms for g in tracked]
    return {
        "frames": len(logs),
        "in_view_frames": len(in_view),
        "posed_frames": len(posed),
        "kept_fraction": len(posed) / len(in_view) if in_view else float("nan"),
        "posed_out_of_view": int(sum(not g.in_view and np.isfinite(g.t_err) for g in logs)),
        "mask_iou_median": med(iou),
        "mask_iou_p10": pct(iou, 10),
        "track_losses": int(sum(g.track_lost for g in logs)),
        "reregistrations": int(sum(g.status in (REGISTERED_SEEDED, REGISTERED_COLD) for g in logs)),
        "t_err_median_mm": med(te) * 1e3,
        "t_err_p90_mm": pct(te, 90) * 1e3,
        "r_err_median_deg": med(re),
        "r_err_p90_deg": pct(re, 90),
        "add_s_median_mm": med(ad) * 1e3,
        "add_s_ok_fraction": float(np.mean(np.asarray(ad) < 0.1 * diameter)) if ad else float("nan"),
        "render_ms_median": med([g.render_ms for g in logs]),
        "sensor_noise_ms_median": med([g.noise_ms for g in logs]),
        "mask_ms_median": med([g.mask_ms for g in logs]),
        "mask_cpu_ms_median": med([g.mask_cpu_ms for g in logs]),
        "track_ms_median": med([g.pose_ms for g in tracked]),
        "frame_ms_median": med(frame_ms),
        "frame_ms_p95": pct(frame_ms, 95),
    }


def _random_view_pose(sim: PerceptionSim, rng: np.random.Generator, upright: bool) -> np.ndarray:
    c = sim.view_centre()
    p = c + np.array([*rng.uniform(-0.08, 0.08, 2), 0.0])
    if upright:
        p[2] = sim.obj.rest_height
        R = quat_to_mat(rotvec_to_quat(np.array([0, 0, rng.uniform(-np.pi, np.pi)])))
    else:
        p[2] = sim.obj.rest_height + rng.uniform(0.0, 0.08)
        R = quat_to_mat(random_quat(rng))
    return make_T(p, R)


def registration_trials(
    sim: PerceptionSim,
    n: int,
    seed: int,
    *,
    seeded: bool,
    prior_pos_sigma: float = 0.015,
    prior_rot_sigma_deg: float = 10.0,
    cfg: PerceptionConfig | None = None,
    mask: str = "sensor",
) -> list[dict]:
    """Registration alone on ``n`` random views (half upright on the table, half arbitrary; the arm
    at home moved by up to the camera-sway amplitude per joint), on the mask from ``mask``
    (``sensor``: :class:`~karl.perception.depth_segmentation.DepthMaskTracker` on the view, no
    prior; ``gt``: the segmentation).  A view where the sensor mask finds nothing is a failure.

    Seeded trials use a prior = truth perturbed by N(0, ``prior_pos_sigma``) per axis and a
    rotation of N(0, ``prior_rot_sigma_deg``) per axis: an EKF mean after a short loss.
    Success = ADD-S < 10% of the object's diameter.
    """
    cfg = cfg or load_perception_config()
    rng = np.random.default_rng(seed)
    reg = IcpRegistrar(sim.obj, cfg)
    segmenter = sim.sensor_masks(cfg, seed=seed) if mask == "sensor" else None
    sym = object_symmetry(sim.obj)
    out = []
    for i in range(n):
        T_w = _random_view_pose(sim, rng, upright=i % 2 == 0)
        sim.set_state(T_w, sim.home + CAMERA_SWAY_AMPLITUDE * rng.uniform(-1, 1, 6))
        frame = sim.render(rng)
        ok = valid_depth(frame.depth)
        truth = sim.gt_mask(frame)
        m = truth if segmenter is None else segmenter.segment(frame).mask
        T_gt = invert(frame.T_world_cam) @ T_w
        prior = None
        if seeded:
            prior = T_gt.copy()
            prior[:3, 3] += rng.normal(0, prior_pos_sigma, 3)
            prior[:3, :3] = (
                quat_to_mat(rotvec_to_quat(rng.normal(0, np.deg2rad(prior_rot_sigma_deg), 3))) @ prior[:3, :3]
            )
        r = reg.register(frame, m, prior)
        rec = {
            "mask_iou": mask_iou(None if m is None else m & ok, truth & ok),
            "ms": r.ms,
            "ok": r.ok,
            "reason": r.reason,
            "n_hypotheses": r.n_hypotheses,
            "n_points": r.n_points,
            "fitness": r.fitness,
            "upright": i % 2 == 0,
        }
        if r.ok:
            ad = add_s(r.T_cam_obj, T_gt, reg.cloud)
            rec.update(
                add_s_mm=ad * 1e3,
                success=bool(ad < 0.1 * sim.obj.diameter),
                t_err_mm=float(translation_error(r.T_cam_obj, T_gt)) * 1e3,
                r_err_deg=float(np.rad2deg(rotation_error(r.T_cam_obj, T_gt, sym))),
            )
        else:
            rec.update(add_s_mm=float("nan"), success=False, t_err_mm=float("nan"), r_err_deg=float("nan"))
        out.append(rec)
    return out


def summarise_trials(trials: list[dict]) -> dict:
    ms = [t["ms"] for t in trials]
    return {
        "trials": len(trials),
        "success_rate": float(np.mean([t["success"] for t in trials])) if trials else float("nan"),
        "ms_median": float(np.median(ms)) if ms else float("nan"),
        "ms_p95": float(np.percentile(ms, 95)) if ms else float("nan"),
        "n_hypotheses": int(max(t["n_hypotheses"] for t in trials)) if trials else 0,
        "t_err_median_mm": float(np.nanmedian([t["t_err_mm"] for t in trials])) if trials else float("nan"),
        "r_err_median_deg": float(np.nanmedian([t["r_err_deg"] for t in trials])) if trials else float("nan"),
        "mask_iou_median": float(np.nanmedian([t["mask_iou"] for t in trials])) if trials else float("nan"),
    }


def logs_to_dicts(logs: list[FrameLog]) -> list[dict]:
    return [asdict(g) for g in logs]
