"""Frame-to-frame 6-D tracking by ICP from the previous pose (BundleTrack's role).

:class:`IcpPoseTracker` predicts the new ``T_cam_obj`` from the previous estimate, compensating
the camera's own motion (known from the robot's kinematics: ``frame.T_world_cam``) and, when
``tracking.constant_velocity`` is on, extrapolating the object's last frame-to-frame motion in the
world; then it runs point-to-plane ICP on the masked depth and scores the result like
registration does (ICP fitness × depth/mask consistency).

The track is **lost** (result with ``reason="fitness_collapse"``, tracker uninitialised) when the
score falls below ``tracking.lost_fitness``, or below ``tracking.collapse_ratio`` times its
running mean, or when ICP jumps more than ``tracking.max_step`` from the prediction.  After a loss
the pipeline re-registers (seeded with the EKF mean) and calls :meth:`IcpPoseTracker.init`.
"""

from __future__ import annotations

import time

import numpy as np

from karl.geometry import invert
from karl.objects.spec import ObjectSpec
from karl.perception.camera import RgbdFrame
from karl.perception.config import PerceptionConfig, load_perception_config
from karl.perception.icp import dilate, icp, orthonormalize
from karl.perception.protocols import PoseResult, Reason
from karl.perception.registration import IcpRegistrar


class IcpPoseTracker:
    """Implements :class:`~karl.perception.protocols.PoseTracker`.

    Args:
        obj: the tracked object.
        cfg: perception config (the built-in one by default).
        registrar: reuse an :class:`IcpRegistrar`'s model cloud and scoring (optional).
    """

    def __init__(
        self, obj: ObjectSpec, cfg: PerceptionConfig | None = None, registrar: IcpRegistrar | None = None
    ) -> None:
        self.cfg = cfg or load_perception_config()
        self.reg = registrar or IcpRegistrar(obj, self.cfg)
        self.cloud = self.reg.cloud
        self.reset()

    def reset(self) -> None:
        """Forget the track (next :meth:`track` returns ``not_initialised``)."""
        self._T_world_obj: np.ndarray | None = None  # last estimate (world, or camera if unknown)
        self._T_world_obj_prev: np.ndarray | None = None
        self._T_world_cam: np.ndarray | None = None
        self._fit_mean: float | None = None

    @property
    def initialised(self) -> bool:
        return self._T_world_obj is not None

    def init(
        self,
        T_cam_obj: np.ndarray,
        T_world_cam: np.ndarray | None = None,
        prev_T_world_obj: np.ndarray | None = None,
    ) -> None:
        """Start a track at ``T_cam_obj`` (from registration); ``T_world_cam`` of that frame if known.

        ``prev_T_world_obj``: the object's estimated pose one frame earlier, when there is one (a
        re-registration right after a collapse), so the constant-velocity prediction keeps working.
        """
        T_cam_obj = np.asarray(T_cam_obj, float)
        if T_cam_obj.shape != (4, 4) or not np.all(np.isfinite(T_cam_obj)):
            raise ValueError("T_cam_obj must be a finite (4, 4) pose")
        Twc = np.eye(4) if T_world_cam is None else np.asarray(T_world_cam, float)
        self._T_world_cam = Twc
        self._T_world_obj = Twc @ T_cam_obj
        self._T_world_obj_prev = None if prev_T_world_obj is None else np.asarray(prev_T_world_obj, float)
        self._fit_mean = None

    def predict(self, T_world_cam: np.ndarray) -> np.ndarray:
        """Predicted ``T_cam_obj`` for a frame taken at ``T_world_cam``."""
        T = self._T_world_obj.copy()
        if self.cfg.tracking.constant_velocity and self._T_world_obj_prev is not None:
            P = self._T_world_obj_prev
            T[:3, 3] = 2 * T[:3, 3] - P[:3, 3]
            T[:3, :3] = (self._T_world_obj[:3, :3] @ P[:3, :3].T) @ self._T_world_obj[:3, :3]
            orthonormalize(T)
        return invert(T_world_cam) @ T

    def track(
        self, frame: RgbdFrame, mask: np.ndarray | None, T_prevcam_cam: np.ndarray | None = None
    ) -> PoseResult:
        """Update the track with a new frame and the target's mask in it.

        Camera motion since the last frame comes from ``frame.T_world_cam`` (or ``T_prevcam_cam``
        when frames carry no pose; identity when neither is given).
        """
        t0 = time.perf_counter()
        tc = self.cfg.tracking
        if not self.initialised:
            return PoseResult(None, reason=Reason.NOT_INITIALISED, n_hypotheses=1)
        if frame.T_world_cam is not None:
            Twc = np.asarray(frame.T_world_cam, float)
        elif T_prevcam_cam is not None:
            Twc = self._T_world_cam @ np.asarray(T_prevcam_cam, float)
        else:
            Twc = self._T_world_cam
        P, reason = self.reg.observed_points(frame, mask)
        if P is None:
            # no measurement: the track cannot continue from this frame
            self.reset()
            return PoseResult(None, reason=reason, n_hypotheses=1, ms=(time.perf_counter() - t0) * 1e3)
        T_pred = self.predict(Twc)
        Ps = self.reg._subsample(P, tc.n_points)
        out = icp(Ps, invert(T_pred)[None], self.cloud, self.cfg.icp, tc.iterations)
        T_cam_obj = invert(out.T_obj_cam[0])
        score, cons = self.reg.score(
            T_cam_obj[None], out.fitness, frame, dilate(mask, self.cfg.score.mask_dilate_px)
        )
        fit = float(score[0])
        step = float(np.linalg.norm(T_cam_obj[:3, 3] - T_pred[:3, 3]))
        ms = (time.perf_counter() - t0) * 1e3
        extras = {"icp_fitness": float(out.fitness[0]), "consistency": float(cons[0]), "step": step}
        collapsed = (
            fit < tc.lost_fitness
            or step > tc.max_step
            or (self._fit_mean is not None and fit < tc.collapse_ratio * self._fit_mean)
        )
        if collapsed:
            extras["rejected_T_cam_obj"] = T_cam_obj.tolist()
            extras["fitness_mean"] = self._fit_mean
            self.reset()
            return PoseResult(
                None,
                fitness=fit,
                rmse=float(out.rmse[0]),
                n_points=len(P),
                n_hypotheses=1,
                ms=ms,
                reason=Reason.FITNESS_COLLAPSE,
                extras=extras,
            )
        self._fit_mean = (
            fit if self._fit_mean is None else (1 - tc.fitness_ema) * self._fit_mean + tc.fitness_ema * fit
        )
        self._T_world_obj_prev = self._T_world_obj
        self._T_world_obj = Twc @ T_cam_obj
        self._T_world_cam = Twc
        return PoseResult(
            T_cam_obj,
            fitness=fit,
            rmse=float(out.rmse[0]),
            n_points=len(P),
            n_hypotheses=1,
            ms=ms,
            extras=extras,
        )
