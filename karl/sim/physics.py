"""Physics-mode confirmation of a closure: the gripper really closes, lifts and holds the object.

A standalone, scripted check of one grasp from a given arm state (the env itself judges closures
inside the episode with :class:`karl.task.grasp_event.PhysicsJudge`, on the same sessions).  It is a
scripted run of one :class:`~karl.sim.grasp_physics.GraspSession` (the same physics path the
env's in-episode grasp uses) judged by :func:`~karl.sim.grasp_physics.judge_hold`:

1. **Close** (``close_time`` s, default the 2F-85's ``stroke / speed``): the finger servos close
   at the gripper's speed.  The object follows its scripted velocity (carried kinematically)
   until a finger first touches it, then it is released to physics.  The arm keeps tracking
   the object's velocity meanwhile (what a tracking policy does), so the arm is never frozen.
2. **Stabilise** (``settle_time`` s): the short pause before lifting (KARL §IV-C), arm still.
3. **Lift** (``lift_height`` m, default ``grasp_judge.lift_height``): a rest-to-rest trapezoidal
   vertical TCP motion, at most ``lift_speed`` m/s (default 0.25 m/s, the default motion-limit
   profile's TCP cap) and :data:`LIFT_ACCEL` m/s², commanded as joint targets by a few
   damped-least-squares IK iterations per control period.
4. **Hold** (``hold_time`` s, default ``grasp_judge.hold_time``).

Judged with :func:`judge_hold`: both pads in contact, ``hold_min_opening ≤ opening ≤ stroke``,
the object risen ≥ ``grasp_judge.min_rise`` (scaled with ``lift_height`` when that is
overridden) above its height when closing began, the state finite, no MuJoCo warning.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from karl.objects.spec import ObjectSpec
from karl.sim.grasp_physics import GraspPhysics, GraspState, judge_hold, lift_duration, lift_profile
from karl.sim.kinematics import dh_fk, solve_ik

#: TCP acceleration (m/s²) of the scripted lift.  With the UR5e's ~0.5 m lever arms this keeps
#: joint accelerations near the default profile's 1.4 rad/s².  [DEFAULT]
LIFT_ACCEL = 0.7
#: Control period (s) of the scripted sequence: joint targets are updated this often.
CONTROL_PERIOD = 0.02


@dataclass
class GraspCheckResult:
    held: bool
    lift: float  # m the object rose above its height when closing began
    opening: float  # m between the pads' inner faces at the end
    contact_both: bool  # both pads touched the object at some control step
    reason: str = ""  # judge_hold's reason ("held", "no_contact", "one_pad", ...)


class PhysicsGraspCheck:
    """Reusable physics scene for closure checks of one object (a thin script over :class:`GraspPhysics`;
    ``world`` is its ``"arm"`` or ``"hand"`` world)."""

    def __init__(
        self,
        obj: ObjectSpec,
        scene: str = "simple",
        *,
        close_time: float | None = None,
        settle_time: float = 0.2,
        lift_height: float | None = None,
        lift_speed: float = 0.25,
        hold_time: float | None = None,
        world: str = "arm",
    ) -> None:
        self.physics = GraspPhysics(obj, scene, world=world)
        self.model, self.info, self.cfg = self.physics.model, self.physics.info, self.physics.cfg
        gj = self.cfg.grasp_judge
        self.close_time = self.physics.closing_time if close_time is None else close_time
        self.settle_time = settle_time
        self.lift_height = gj.lift_height if lift_height is None else lift_height
        self.lift_speed = lift_speed
        self.hold_time = gj.hold_time if hold_time is None else hold_time
        if self.lift_height != gj.lift_height:
            gj = dataclasses.replace(gj, min_rise=gj.min_rise * self.lift_height / gj.lift_height,
                                     lift_height=self.lift_height)
        self._judge_cfg = dataclasses.replace(self.cfg, grasp_judge=gj)
        #: the last check's final state and its ``MjData``
        self.last_state: GraspState | None = None
        self.data = None

    def check(
        self,
        q: np.ndarray,
        p_world_obj: np.ndarray,
        q_world_obj: np.ndarray,
        v_world: np.ndarray | None = None,
    ) -> GraspCheckResult:
        """Run close → stabilise → lift → hold from arm angles ``q`` (rad) and the object pose (world).

        ``v_world`` (3,) m/s is the object's scripted velocity until it is touched.
        """
        q = np.asarray(q, float)
        v = np.zeros(3) if v_world is None else np.asarray(v_world, float)
        zero = np.zeros(3)
        sess = self.physics.begin(q, np.zeros(6), p_world_obj, q_world_obj, v, zero)
        z0 = float(np.asarray(p_world_obj, float)[2])
        h = CONTROL_PERIOD
        T_start = dh_fk(q[None])[0]  # base frame; world differs by a translation only
        q_cmd = q.copy()

        def track(offset: np.ndarray) -> np.ndarray:
            goal = T_start.copy()
            goal[:3, 3] += offset
            return solve_ik(goal, q_cmd, iters=3)[0]

        # 1. close while following the object's velocity
        n_close = int(np.ceil(self.close_time / h - 1e-9))
        for k in range(n_close):
            q_cmd = track(v * (k + 1) * h)
            sess.advance(q_cmd, h, True, v_obj=v, w_obj=zero)
        # 2. stabilise
        for _ in range(int(round(self.settle_time / h))):
            sess.advance(q_cmd, h, True)
        # 3. lift along the trapezoidal profile, 4. hold
        T_start = dh_fk(q_cmd[None])[0]
        n_lift = int(np.ceil(lift_duration(self.lift_height, self.lift_speed, LIFT_ACCEL) / h))
        for k in range(n_lift):
            z = float(lift_profile((k + 1) * h, self.lift_height, self.lift_speed, LIFT_ACCEL))
            q_cmd = track(np.array([0.0, 0.0, z]))
            sess.advance(q_cmd, h, True)
        st = sess.state()
        for _ in range(int(round(self.hold_time / h))):
            st = sess.advance(q_cmd, h, True)
        self.last_state, self.data = st, sess.data
        verdict = judge_hold(st, z0, self._judge_cfg)
        return GraspCheckResult(
            held=verdict.held,
            lift=float(st.object_height - z0),
            opening=float(st.opening),
            contact_both=sess.max_pads_in_contact == 2,
            reason=verdict.reason,
        )
