"""karl: Kalman-filter Assisted Reinforcement Learner for eye-on-hand dynamic grasping.

A CPU-first toolkit: MuJoCo simulation of a UR5e + Robotiq 2F-85 with a wrist RGB-D
camera, perception, an EKF over the object pose, a PPO controller trained through a
six-stage curriculum, and the paper's evaluations.  See ``ARCHITECTURE.md``.
"""

from __future__ import annotations

import os

# MuJoCo picks its OpenGL backend when it is first imported; headless EGL is the default here
# (set MUJOCO_GL=osmesa or glfw before importing karl to override).
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"

__all__ = ["__version__"]

try:  # gymnasium.make("karl/DynamicGrasp-v0", ...) once karl is imported (karl.envs)
    from karl.envs import register_envs

    register_envs()
except ImportError:  # pragma: no cover - gymnasium is a dependency; a broken install must not break `import karl`
    pass
