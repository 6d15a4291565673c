"""Held / empty from the finger opening."""

import numpy as np
import pytest

from karl.grasping import finger_opening, grasp_held, grasp_outcome
from karl.sim.config import load_robot_config
from karl.sim.robot import gripper_geometry


def test_opening_from_slides():
    geo = gripper_geometry()
    assert finger_opening(geo, np.zeros(2)) == pytest.approx(geo.max_opening)
    closed = finger_opening(geo, np.full((3, 2), geo.slide_travel))
    assert closed.shape == (3,) and np.all(closed < 0.003)


def test_held_threshold_and_outcome_codes():
    thr = load_robot_config().gripper.hold_min_opening
    op = np.array([0.0015, thr - 1e-4, thr + 1e-4, 0.066])
    assert grasp_held(op, thr).tolist() == [False, False, True, True]
    out = grasp_outcome(op, np.array([True, True, True, False]), thr)
    assert out.tolist() == [0, 0, 1, -1]
    with pytest.raises(ValueError):
        grasp_outcome(op, np.array([True]), thr)
