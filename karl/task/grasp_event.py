"""The grasp as an event that takes time: per-env phases and the two judges.

Phases of one env's gripper (``GraspEvent.phase``), each a number of control steps::

    OPEN ──close──> CLOSING ──judge passes──> SETTLE ──> LIFT ──> HOLD ──judge passes──> success
                      │ fails                                         │ fails
                      v                                               v
                   REOPENING ──────────────> OPEN  <──────────────────┘

* CLOSING lasts the 2F-85's closing time (``stroke / speed`` of ``robot.toml [gripper]``); the
  policy keeps acting and the object keeps moving.
* SETTLE (``settle_time``, the stabilisation pause before lifting, KARL §IV-C), LIFT
  (``lift_height`` straight up at the motion-limit profile's TCP speed) and HOLD (``hold_time``)
  are scripted: the policy's arm action is ignored.
* REOPENING takes the same time as closing; the policy acts meanwhile, retries are not capped
  (unless ``max_grasp_attempts`` says so, a training option).

Judges (``EnvConfig.judge``):

* ``kinematic`` (training): a closure passes when, at every step of CLOSING, all gripper keypoints
  are within ``close_distance`` of the grasp keypoints on the *true* object pose (up to the
  object's symmetry) and the TCP moves relative to the object slower than ``close_max_rel_speed``.
  The lift and hold are then time the episode spends without steps: time to grasp = end of
  closing + settle + lift + hold (see :func:`kinematic_lift_time`).
* ``physics`` (evaluation): :class:`PhysicsJudge` runs each closure in MuJoCo physics inside the
  episode (:mod:`karl.sim.grasp_physics`): the arm moves as commanded, the object is carried by its
  scripted motion until both pads touch it, then it is under contact forces and gravity; SETTLE,
  LIFT and HOLD are stepped for real and the hold test decides.
"""

from __future__ import annotations

import numpy as np

PHASE_OPEN = 0
PHASE_CLOSING = 1
PHASE_SETTLE = 2
PHASE_LIFT = 3
PHASE_HOLD = 4
PHASE_REOPENING = 5
PHASE_NAMES = ("open", "closing", "settle", "lift", "hold", "reopening")
#: Phases in which the scripted lift, not the policy, commands the arm.
SCRIPTED_PHASES = (PHASE_SETTLE, PHASE_LIFT, PHASE_HOLD)


def kinematic_lift_time(settle_time: float, lift_height: float, tcp_speed: float, hold_time: float) -> float:
    """Seconds the kinematic judge adds after a passed closure: settle + lift + hold.

    The lift runs at the profile's TCP speed with a 0.2 s allowance for accelerating and the final
    approach to the height (the physics lift's P-controller slows down over the last centimetres).
    """
    return settle_time + lift_height / tcp_speed + 0.2 + hold_time


class KinematicJudge:
    """Closure test held over the whole closing time (module docstring)."""

    def __init__(self, n: int, close_distance: float, max_rel_speed: float) -> None:
        self.close_distance = close_distance
        self.max_rel_speed = max_rel_speed
        self.ok = np.zeros(n, bool)
        self.worst_err = np.zeros(n)  # m, largest keypoint error seen during the closure

    def begin(self, idx: np.ndarray) -> None:
        self.ok[idx] = True
        self.worst_err[idx] = 0.0

    def observe(self, closing: np.ndarray, err_true: np.ndarray, rel_speed: np.ndarray) -> None:
        """One CLOSING step: keypoint error (m) on the true pose and TCP-object speed (m/s)."""
        good = (err_true < self.close_distance) & (rel_speed < self.max_rel_speed)
        self.ok = np.where(closing, self.ok & good, self.ok)
        self.worst_err = np.where(closing, np.maximum(self.worst_err, err_true), self.worst_err)


class PhysicsJudge:
    """One MuJoCo physics session per closing env, stepped with the env (module docstring)."""

    def __init__(self, obj, scene: str) -> None:
        from karl.sim.grasp_physics import GraspPhysics

        self.world = GraspPhysics(obj, scene)
        self.sessions: dict[int, object] = {}
        self.z_start: dict[int, float] = {}
        self.reasons: dict[int, str] = {}

    @property
    def closing_time(self) -> float:
        return float(self.world.closing_time)

    def begin(self, i: int, q, qvel, p_obj, q_obj, v_obj, w_obj) -> None:
        self.sessions[i] = self.world.begin(q, qvel, p_obj, q_obj, v_obj, w_obj)
        self.z_start[i] = float(p_obj[2])

    def advance(self, i: int, q_next, dt: float, close: bool, p_obj, q_obj, v_obj, w_obj):
        s = self.sessions[i]
        s.advance(q_next, dt, close, p_obj, q_obj, v_obj, w_obj)
        return s.state()

    def state(self, i: int):
        return self.sessions[i].state()

    def closure_holds(self, i: int) -> bool:
        """End of CLOSING: every test of :func:`~karl.sim.grasp_physics.judge_hold` but the rise
        (both pads on the object, opening within [hold minimum, stroke], fingers did not start
        inside the object, state finite, no MuJoCo warning)."""
        from karl.sim.grasp_physics import judge_hold

        st = self.sessions[i].state()
        v = judge_hold(st, st.object_height - 1.0, None)  # a rise of 1 m: only the other tests count
        self.reasons[i] = "closure:" + v.reason
        return bool(v.held)

    def hold_verdict(self, i: int) -> bool:
        from karl.sim.grasp_physics import judge_hold

        v = judge_hold(self.sessions[i].state(), self.z_start[i], None)
        self.reasons[i] = v.reason
        return bool(v.held)

    def end(self, i: int) -> None:
        self.sessions.pop(i, None)
        self.z_start.pop(i, None)

    def end_all(self, idx) -> None:
        for i in np.asarray(idx).reshape(-1).tolist():
            self.end(int(i))
