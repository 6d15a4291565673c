"""Rendered perception for one simulated episode: wrist-camera frames → pose measurements.

:class:`RenderedMeasurement` poses a visual copy of the scene from the simulator's state,
renders depth + segmentation from the wrist camera, and runs
:class:`~karl.perception.rendered.RenderedPerception` (language target → mask → cold
registration, then frame-to-frame tracking; seeded re-registration with the EKF mean after a
loss).  Called as the ``perceive`` hook of :meth:`karl.task.env.BatchedEnv.step`, it
replaces the oracle with real rendered perception — Algorithm 1's perception branch.
"""

from __future__ import annotations

from collections import Counter

import mujoco
import numpy as np

from karl.objects.spec import ObjectSpec
from karl.perception.camera import WristCamera, object_geom_ids
from karl.perception.rendered import RenderedPerception
from karl.sim.config import SceneConfig
from karl.sim.scene import build_scene


class RenderedMeasurement:
    """Perception on rendered frames for a single-env :class:`BatchedEnv`."""

    def __init__(self, obj: ObjectSpec, request: str, scene: str = "simple", seed: int = 0) -> None:
        self.model, self.info = build_scene(obj, SceneConfig(object=obj.name, scene=scene, visual=True), mode="kinematic")
        self.data = mujoco.MjData(self.model)
        self.camera = WristCamera(self.model, "wrist_cam")
        targets = {obj.name: object_geom_ids(self.model, self.info.object_body)}
        self.perception = RenderedPerception(obj, targets)
        self.request = request
        self.started = False
        self.rng = np.random.default_rng(seed)
        self.status: Counter[str] = Counter()
        self.ms: list[float] = []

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
        if step.T_world_obj is None:
            return np.tile(np.eye(4), (1, 1, 1)), np.array([False])
        return step.T_world_obj[None], np.array([True])

    def close(self) -> None:
        self.camera.close()

