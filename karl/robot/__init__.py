"""Robots and cameras behind two small protocols, a safety layer in front of every robot, and the
live control loop that runs KARL on them (simulated or real).

Modules, bottom-up:

* :mod:`karl.robot.robot`, :mod:`karl.robot.camera`: the :class:`Robot` and :class:`Camera` protocols.
* :mod:`karl.robot.sim` (the default, what every test uses), :mod:`karl.robot.rtde` (a UR5e through
  ``ur_rtde``, the 2F-85 through the UR's gripper socket) and :mod:`karl.robot.realsense` (an L515 or
  D4xx through ``pyrealsense2``): the backends.  ``rtde`` and ``realsense`` import their libraries only
  when opened, so the core install stays light (``pip install 'karl[real]'`` adds them).
* :mod:`karl.robot.safety`: :class:`~karl.robot.safety.SafeRobot`, the rules every command passes.
* :mod:`karl.robot.backends`: :func:`open_robot` / :func:`open_camera`, the one way to get a backend
  (a robot always comes wrapped in the safety layer).
* :mod:`karl.robot.agent`: perception → EKF → policy on live sensor data; :mod:`karl.robot.session`:
  the control loop; :mod:`karl.robot.record`: the session file; :mod:`karl.robot.replay`: offline
  replay; :mod:`karl.robot.handeye`: ChArUco hand-eye calibration.

Frames: ``base`` = the robot's REP-103 base frame (x forward, z up), at ``robot.toml arm.base_pos`` in
the world; ``flange`` = the UR ``tool0`` frame; ``cam`` = the camera's optical frame in the OpenCV
convention (x right, y down, z forward).  ``T_a_b`` is the pose of frame b in frame a.
"""

from karl.robot.camera import Camera, CameraIntrinsics
from karl.robot.robot import JointState, Robot

__all__ = ["Camera", "CameraIntrinsics", "JointState", "Robot"]
