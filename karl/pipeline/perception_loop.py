"""Rendered perception for one simulated episode: wrist-camera frames → pose measurements.

:class:`RenderedMeasurement` poses a visual copy of the scene from the simulator's state,
renders depth + segmentation from the wrist camera, and runs
:class:`~karl.perception.rendered.RenderedPerception` (language target → mask → cold
registration, then frame-to-frame tracking; seeded re-registration with the EKF mean after a
loss).  Called as the ``perceive`` hook of :meth:`karl.task.env.BatchedEnv.step`, it
replaces the oracle with real rendered perception — Algorithm 1's perception branch.

The mask comes from the sensor data by default (``mask="sensor"``: depth with the table plane
and the robot, rendered alone at the arm's joint state, removed; the cluster that fits the
object's model kept).  The segmentation buffer is then used only to score that mask
(:attr:`RenderedMeasurement.iou`, IoU against the object's pixels with depth).  ``mask="gt"``
takes the mask from the segmentation itself, for comparison.
"""

from __future__ import annotations

from collections import Counter

import mujoco
import numpy as np

from karl.objects.spec import ObjectSpec
from karl.perception.camera import WristCamera, object_geom_ids, valid_depth
from karl.perception.depth_segmentation import mask_iou
from karl.perception.rendered import build_perception
from karl.sim.config import SceneConfig
from karl.sim.scene import build_scene


class RenderedMeasurement:
    """Perception on rendered frames for a single-env :class:`BatchedEnv`.

    Args:
        obj: the target object.
        request: the spoken request ("grab that coffee cup").
        scene: ``simple`` or ``complex``.
        seed: seeds the depth noise and the segmenter.
        mask: ``sensor`` (depth + robot model, the default) or ``gt`` (segmentation buffer).

    ``iou`` collects, per frame where the object is in view, the IoU of the pipeline's mask with
    the object's segmented pixels that carry depth (1.0 for ``gt``); ``ms`` the perception time.
    """

    def __init__(
        self, obj: ObjectSpec, request: str, scene: str = "simple", seed: int = 0, mask: str = "sensor"
    ) -> None:
        self.model, self.info = build_scene(obj, SceneConfig(object=obj.name, scene=scene, visual=True), mode="kinematic")
        self.data = mujoco.MjData(self.model)
        self.camera = WristCamera(self.model, "wrist_cam")
        self.object_geoms = object_geom_ids(self.model, self.info.object_body)
        self.mask = mask
        self.perception = build_perception(
            obj, mask, camera=self.camera, data=self.data, object_geoms=self.object_geoms, seed=seed
        )
        self.iou: list[float] = []
        self.request = request
        self.started = False
        self.rng = np.random.default_rng(seed)
        self.status: Counter[str] = Counter()
        self.ms: list[float] = []
        self.last_mask: np.ndarray | None = None  # (H, W) bool: the pipeline's mask of the last frame, None if lost

    def _frame(self, sim) -> object:
        d, info = self.data, self.info
        d.qpos[:] = info.home_qpos
        d.qpos[info.arm_qpos_adr] = sim.q[0]
        oa = info.object_qpos_adr
        d.qpos[oa : oa + 3] = sim.motion.p_world_obj[0]
        d.qpos[oa + 3 : oa + 7] = sim.motion.q_world_obj[0]
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_camlight(self.model, d)
        return self.camera.render(d, rng=self.rng)

    def __call__(self, sim, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        frame = self._frame(sim)
        if not self.started:
            det = self.perception.start(frame, self.request)
            self.started = det.ok
            if not det.ok:
                self.status["not_detected"] += 1
                return np.tile(np.eye(4), (1, 1, 1)), np.array([False])
        prior = sim.ekf.T_world_obj[0] if sim.ekf.initialized[0] else None
        step = self.perception.step(frame, prior_T_world_obj=prior)
        self.status[step.status] += 1
        self.ms.append(step.mask_ms + step.pose_ms)
        self._score_mask(frame, step.mask)
        self.last_mask = step.mask
        if step.T_world_obj is None:
            return np.tile(np.eye(4), (1, 1, 1)), np.array([False])
        return step.T_world_obj[None], np.array([True])

    def _score_mask(self, frame, mask: np.ndarray | None) -> None:
        """IoU of the pipeline's mask with the segmentation (scoring only, never fed back)."""
        ok = valid_depth(frame.depth)
        truth = np.isin(frame.geom_ids, self.object_geoms) & ok
        if truth.sum() >= self.perception.cfg.mask.min_pixels:
            self.iou.append(mask_iou(None if mask is None else mask & ok, truth))

    def close(self) -> None:
        self.camera.close()

