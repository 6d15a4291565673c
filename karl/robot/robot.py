"""The :class:`Robot` protocol: a UR5e-like arm with a parallel gripper, driven by joint speeds.

A backend reports the joint state and the flange pose, follows a joint-velocity command until the
next one, opens and closes the gripper and stops.  It also owns the clock the control loop runs on:
:meth:`Robot.time` and :meth:`Robot.sleep_until` (wall-clock seconds on hardware; simulated seconds
in :mod:`karl.robot.sim`, whose world advances only inside ``sleep_until``), so one loop serves both.

Units: rad, rad/s, m, s.  Frames: ``T_base_flange`` is the flange (``tool0``) in the REP-103 base
frame.  Joint order: shoulder_pan, shoulder_lift, elbow, wrist_1, wrist_2, wrist_3.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

#: Number of arm joints (UR5e).
N_JOINTS = 6


@dataclass(frozen=True)
class JointState:
    """One reading of the arm.

    Attributes:
        t: time stamp on the robot's clock (:meth:`Robot.time`), s.
        q: (6,) joint angles, rad.
        qd: (6,) joint speeds, rad/s (measured on hardware; the followed command in simulation).
    """

    t: float
    q: np.ndarray
    qd: np.ndarray


@runtime_checkable
class Robot(Protocol):
    """An arm driven by joint speeds, with a gripper (see the module docstring)."""

    def time(self) -> float:
        """Now on the robot's clock, s."""
        ...

    def sleep_until(self, t: float) -> None:
        """Return at time ``t`` (s, robot clock); a simulated robot advances its world to ``t``."""
        ...

    def joint_state(self) -> JointState:
        """The arm's current joint angles and speeds."""
        ...

    def T_base_flange(self) -> np.ndarray:
        """(4, 4) flange pose in the base frame from the controller's own kinematics."""
        ...

    def command_joint_velocity(self, qd: np.ndarray) -> None:
        """Follow joint speeds ``qd`` (6,) rad/s until the next command (or :meth:`stop`)."""
        ...

    def gripper_open(self) -> None:
        """Start opening the gripper (returns at once)."""
        ...

    def gripper_close(self) -> None:
        """Start closing the gripper (returns at once)."""
        ...

    def gripper_width(self) -> float:
        """Opening between the finger pads, m (0 = closed)."""
        ...

    def stop(self) -> None:
        """Bring the arm to rest (hardware: decelerate at the arm's stopping acceleration) and hold."""
        ...

    def close(self) -> None:
        """Stop and release the connection."""
        ...


def check_joint_vector(x: np.ndarray, name: str) -> np.ndarray:
    """``x`` as a (6,) float64 array; a wrong shape is a ``ValueError`` naming ``name``."""
    a = np.asarray(x, dtype=float).reshape(-1)
    if a.shape != (N_JOINTS,):
        raise ValueError(f"{name} must have {N_JOINTS} values (one per UR5e joint), got shape {np.shape(x)}")
    return a
