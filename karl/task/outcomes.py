"""Episode outcomes of the dynamic-grasping task, defined once for every method.

The paper's metrics (KARL §V, percent of episodes) plus karl's grasp failure:

* ``success``: the object was held at the end of the hold after the lift (the grasp judge's
  test, :mod:`karl.task.grasp_event`); time to grasp is when that test passes.
* ``timeout``: the episode's time limit ran out first (a *truncation*: PPO bootstraps on it).
* ``collision``: the robot touched the table, an obstacle, itself or the object with anything
  but the finger pads.  A collision on the same step as a success outranks it.
* ``tracking_failure``: **the object was not recovered**: no fresh perception pose (tracker,
  or a re-registration for KARL) arrived for longer than ``tracking_failure_after`` seconds
  counted while the gripper is open or reopening and no forced blackout hides the object.  A
  grasp event in progress (closing, settle, lift, hold) pauses that clock: the object is then in
  the hand, where the fingers, not the camera, tell where it is.  A forced blackout (the
  experiment's stimulus, KARL §V-D) pauses it too: the clock measures how long a method takes to
  get the object back once it could be seen, so a 3 s blackout followed by a 0.1 s
  re-registration is a recovery, not a failure.  A loss with another cause (out of view,
  occluded, thrown by a spike) runs the clock from its start.  EARL has no re-registration, so
  any loss its tracker cannot bridge ends here.
* ``grasp_failure``: only with a cap on grasp attempts (``max_grasp_attempts > 0``, a training
  option); the paper has no cap, so failed grasps cost time and end as timeouts.
"""

from __future__ import annotations

OUTCOME_RUNNING = 0
OUTCOME_SUCCESS = 1
OUTCOME_TIMEOUT = 2
OUTCOME_COLLISION = 3
OUTCOME_TRACKING = 4
OUTCOME_GRASP_FAIL = 5
OUTCOME_NAMES = {
    OUTCOME_RUNNING: "running",
    OUTCOME_SUCCESS: "success",
    OUTCOME_TIMEOUT: "timeout",
    OUTCOME_COLLISION: "collision",
    OUTCOME_TRACKING: "tracking_failure",
    OUTCOME_GRASP_FAIL: "grasp_failure",
}
