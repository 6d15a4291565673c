"""Grasp outcome from the finger opening: held or empty.

A closed 2F-85 that holds something stalls on it, so its opening stays above the
object-free closed opening; an empty gripper closes (almost) fully.  The test is the one
the real gripper's object-detection bit makes, on the position only:

``held = opening > hold_min_opening`` (``gripper.hold_min_opening`` in ``config/robot.toml``).

Grasp sampling keeps widths above it (``SamplerConfig.min_width``), so a verified grasp is
always reported as held by this test.
"""

from __future__ import annotations

import numpy as np

from karl.sim.robot import GripperGeometry


def finger_opening(geo: GripperGeometry, finger_qpos: np.ndarray) -> np.ndarray:
    """Inner-face opening (m) from the slide joint positions (..., 2) or (...,) (0 = open)."""
    q = np.asarray(finger_qpos, float)
    if q.ndim >= 1 and q.shape[-1] == 2:
        q = q.mean(axis=-1)
    return geo.opening(q)


def grasp_held(opening: np.ndarray | float, hold_min_opening: float) -> np.ndarray:
    """(N,) bool: the closed gripper holds something (opening (N,) m above ``hold_min_opening``)."""
    return np.asarray(opening, float) > hold_min_opening


def grasp_outcome(
    opening: np.ndarray,
    commanded_closed: np.ndarray,
    hold_min_opening: float,
) -> np.ndarray:
    """Per env: 1 = closed and holding, 0 = closed and empty, -1 = not (commanded) closed.

    Args:
        opening: (N,) current inner-face opening (m).
        commanded_closed: (N,) bool, the gripper was commanded closed and has had time to close.
        hold_min_opening: m, from the robot config.
    """
    opening = np.asarray(opening, float)
    closed = np.asarray(commanded_closed, bool)
    if opening.shape != closed.shape:
        raise ValueError(f"opening {opening.shape} and commanded_closed {closed.shape} must have one shape")
    out = np.where(grasp_held(opening, hold_min_opening), 1, 0)
    return np.where(closed, out, -1)
