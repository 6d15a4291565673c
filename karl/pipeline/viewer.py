"""``karl run --viewer``: MuJoCo's passive viewer following the episode, for people with a display.

:class:`PassiveViewer` is an :class:`~karl.pipeline.run.EpisodeObserver`: on ``start`` it builds a
visual copy of the scene and opens ``mujoco.viewer.launch_passive`` on it; after every control step
it poses that copy from the simulator (arm joints, true object pose, gripper) and syncs the window,
paced to real time (one control period per step at most; slower perception runs slower).  Closing
the window lets the episode run on without it.

Without a display the viewer cannot open: :func:`check_display` says so in one line
(:class:`ViewerUnavailableError`) before any simulation work, instead of hanging in GLFW.
"""

from __future__ import annotations

import os
import queue
import sys
import threading
import time
import warnings
from typing import Any

from karl.errors import KarlError

#: s to wait for the viewer window before giving up (its GL context comes up in a thread).
OPEN_TIMEOUT_S = 20.0


class ViewerUnavailableError(KarlError):
    """The MuJoCo viewer cannot open here (no display, no GLFW, or macOS without ``mjpython``)."""


def check_display() -> None:
    """Fail (one line) unless a window can be opened: a display is set and GLFW can connect to it."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ViewerUnavailableError(
            "--viewer needs a display, and none is set (DISPLAY and WAYLAND_DISPLAY are empty): run on a desktop "
            "session or with X forwarding (ssh -X), or watch the video karl run writes (rollout.mp4 in --out)")
    try:
        import glfw
    except ImportError:
        raise ViewerUnavailableError("--viewer needs the glfw package (pip install glfw)") from None
    if sys.platform == "darwin":
        from mujoco import viewer

        if not isinstance(getattr(viewer, "_MJPYTHON", None), getattr(viewer, "_MjPythonBase", ())):
            raise ViewerUnavailableError("--viewer on macOS needs MuJoCo's launcher: run `mjpython -m karl_cli.main run "
                                         "--viewer ...` instead of `karl run --viewer ...`")
        return
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ok = glfw.init()
    if not ok:
        why = "; ".join(str(w.message) for w in caught) or "glfw.init() failed"
        shown = os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
        raise ViewerUnavailableError(f"--viewer cannot open a window on display {shown!r} ({why})")
    glfw.terminate()


class PassiveViewer:
    """Episode observer showing the simulation in MuJoCo's passive viewer (module docstring).

    Args:
        realtime: pace the steps to the control period (s per step) so the motion looks as fast as it is.
    """

    def __init__(self, realtime: bool = True) -> None:
        check_display()
        self.realtime = realtime
        self._handle: Any = None
        self._model = self._data = self._info = None
        self._dt = 0.1
        self._last = 0.0

    def start(self, sim, perceive) -> None:
        import mujoco

        from karl.sim.config import SceneConfig
        from karl.sim.scene import build_scene

        self._model, self._info = build_scene(sim.obj, SceneConfig(object=sim.obj.name, scene=sim.cfg.scene, visual=True),
                                              mode="kinematic")
        self._data = mujoco.MjData(self._model)
        self._dt = sim.cfg.dt
        self._pose(sim)
        self._handle = _launch(self._model, self._data)
        self._last = time.perf_counter()

    def step(self, k: int, sim, perceive) -> None:
        h = self._handle
        if h is None or not h.is_running():
            return
        with h.lock():
            self._pose(sim)
        if self.realtime:
            time.sleep(max(0.0, self._dt - (time.perf_counter() - self._last)))
        h.sync()
        self._last = time.perf_counter()

    def finish(self, summary: dict[str, Any]) -> None:
        if self._handle is not None:
            self._handle.close()
            self._handle = None

    def _pose(self, sim) -> None:
        from karl.pipeline.video import pose_scene

        m = sim.motion
        pose_scene(self._model, self._data, self._info, sim.q[0], m.p_world_obj[0], m.q_world_obj[0], bool(sim.closed[0]))


def _launch(model, data):
    """``mujoco.viewer.launch_passive`` with a time limit: if the window's thread dies, MuJoCo's own
    call would wait for it forever."""
    try:
        from mujoco import viewer
    except (ImportError, RuntimeError) as e:
        raise ViewerUnavailableError(f"--viewer: MuJoCo's viewer cannot load here ({e})") from None
    box: queue.Queue = queue.Queue(1)

    def run() -> None:
        try:
            box.put(("ok", viewer.launch_passive(model, data, show_left_ui=False, show_right_ui=False)))
        except Exception as e:  # noqa: BLE001 - whatever stops the window is reported in one line
            box.put(("error", e))

    threading.Thread(target=run, daemon=True, name="karl-viewer").start()
    try:
        kind, value = box.get(timeout=OPEN_TIMEOUT_S)
    except queue.Empty:
        raise ViewerUnavailableError(f"--viewer: the MuJoCo viewer did not open within {OPEN_TIMEOUT_S:g} s") from None
    if kind == "error":
        raise ViewerUnavailableError(f"--viewer: the MuJoCo viewer failed to open ({type(value).__name__}: {value})")
    return value
