"""The ``rtde`` backend: a UR5e through ``ur_rtde``, the Robotiq 2F-85 through the UR's gripper socket.

**Not run on hardware yet** (see ``docs/real-robot.md``): written against ur_rtde's documented
interface (``RTDEReceiveInterface``, ``RTDEControlInterface``) and the Robotiq URCap's socket protocol.

* Joint state: ``getActualQ`` / ``getActualQd`` of the receive interface; the clock is the host's
  monotonic clock (:func:`time.monotonic`), the one camera frames are stamped with.
* Joint-velocity commands: a thread of its own sends ``speedJ(q̇, a, 1/rate)`` every controller cycle
  (``rate_hz``, 500 Hz for the e-Series) with the latest command (``initPeriod`` / ``waitPeriod`` keep
  the rate), so the 10–20 Hz control loop never has to meet the controller's deadline; :meth:`stop`
  makes the thread send ``speedStop(deceleration)``, and closing always ends with ``speedStop``
  then ``stopScript``.
* Flange pose: ``getForwardKinematics(q, tcp_offset=0)`` (the controller's calibrated kinematics),
  turned from the UR base frame into karl's REP-103 base frame (a half turn about z).
* Gripper: the Robotiq URCap listens on port 63352 for ASCII commands (``SET ACT 1``, ``SET GTO 1``,
  ``SET POS n`` with n in 0–255, 0 = open, ``GET POS``); the opening is read as ``stroke · (1 − n/255)``,
  a linear approximation of the 2F-85's linkage.
* ``read_only=True`` (dry runs) opens only the receive interface and never activates the gripper: no
  command can reach the arm.  The flange pose then comes from the nominal DH chain.

``ur_rtde`` is imported only here, when the backend is opened: without it (``pip install 'karl[real]'``)
opening fails with a one-line :class:`~karl.errors.MissingExtraError`.
"""

from __future__ import annotations

import logging
import socket
import threading
import time

import numpy as np

from karl.errors import HardwareError, MissingExtraError
from karl.geometry import make_T, rotvec_to_quat
from karl.robot.robot import JointState, check_joint_vector
from karl.sim.kinematics import T_BASE_DHBASE, dh_fk

log = logging.getLogger(__name__)

#: TCP port of the Robotiq URCap's gripper socket on the UR controller.
GRIPPER_PORT = 63352
#: UR e-Series controller cycle (Hz).
CONTROLLER_HZ = 500.0


def _import_ur_rtde():
    try:
        import rtde_control  # noqa: F401
        import rtde_receive
    except ImportError:
        raise MissingExtraError(
            "the rtde backend needs ur_rtde, which is not installed: pip install 'karl[real]' "
            "(or pip install ur_rtde)"
        ) from None
    import rtde_control

    return rtde_control, rtde_receive


class RobotiqSocketGripper:
    """The 2F-85 through the Robotiq URCap's socket on the UR controller (``host:63352``)."""

    def __init__(
        self,
        host: str,
        stroke: float,
        *,
        port: int = GRIPPER_PORT,
        timeout_s: float = 2.0,
        activate: bool = True,
        speed: int = 255,
        force: int = 100,
    ) -> None:
        self.stroke = stroke
        try:
            self._sock = socket.create_connection((host, port), timeout=timeout_s)
        except OSError as e:
            raise HardwareError(
                f"cannot reach the 2F-85's gripper socket at {host}:{port} ({e}); is the Robotiq "
                "URCap installed and the gripper connected?"
            ) from None
        self._lock = threading.Lock()
        if activate:
            self._send("SET ACT 1")
            deadline = time.monotonic() + 5.0
            while self._get("STA") != 3:
                if time.monotonic() > deadline:
                    raise HardwareError("the 2F-85 did not finish activating within 5 s")
                time.sleep(0.1)
            self._send(f"SET SPE {int(speed)}")
            self._send(f"SET FOR {int(force)}")
            self._send("SET GTO 1")

    def _send(self, cmd: str) -> str:
        with self._lock:
            self._sock.sendall((cmd + "\n").encode())
            reply = self._sock.recv(1024).decode().strip()
        if cmd.startswith("SET") and reply != "ack":
            raise HardwareError(f"2F-85 refused {cmd!r} (reply {reply!r})")
        return reply

    def _get(self, var: str) -> int:
        reply = self._send(f"GET {var}")
        try:
            _, value = reply.split()
            return int(value)
        except ValueError:
            raise HardwareError(f"unexpected 2F-85 reply {reply!r} to GET {var}") from None

    def move(self, position: int) -> None:
        """Go to ``position`` in 0 (open) … 255 (closed)."""
        self._send(f"SET POS {int(np.clip(position, 0, 255))}")

    def width(self) -> float:
        """Opening between the pads, m (linear in the reported position)."""
        return self.stroke * (1.0 - self._get("POS") / 255.0)

    def close(self) -> None:
        try:
            self._sock.close()
        except OSError:  # pragma: no cover
            pass


class RtdeRobot:
    """A UR5e + 2F-85 through ur_rtde (the :class:`~karl.robot.robot.Robot` protocol; module docstring).

    Args:
        host: the controller's IP address.
        read_only: open the receive interface only (dry runs): commands are refused.
        rate_hz: rate of the ``speedJ`` thread (the controller's cycle).
        acceleration: rad/s² ``speedJ`` may use to reach a new speed (the safety layer has already limited
            the change per control step to the profile's acceleration).
        deceleration: rad/s² of ``speedStop``.
        gripper: connect the 2F-85 (``False``: no gripper; width reads as the stroke).
    """

    name = "rtde"
    realtime = True

    def __init__(
        self,
        host: str,
        *,
        read_only: bool = False,
        rate_hz: float = CONTROLLER_HZ,
        acceleration: float = 1.4,
        deceleration: float = 4.0,
        gripper: bool = True,
    ) -> None:
        rtde_control, rtde_receive = _import_ur_rtde()
        from karl.sim.config import load_robot_config

        self.host = host
        self.read_only = read_only
        self.rate_hz = float(rate_hz)
        self.acceleration = float(acceleration)
        self.deceleration = float(deceleration)
        self.stroke = load_robot_config().gripper.stroke
        try:
            self._recv = rtde_receive.RTDEReceiveInterface(host)
        except Exception as e:  # noqa: BLE001 - ur_rtde raises RuntimeError and others
            raise HardwareError(f"cannot reach the UR controller at {host} over RTDE ({e})") from None
        self._ctrl = None
        self._gripper: RobotiqSocketGripper | None = None
        self._target = np.zeros(6)
        self._moving = False
        self._stop_req = False
        self._lock = threading.Lock()
        self._quit = threading.Event()
        self._thread: threading.Thread | None = None
        if read_only:
            if gripper:
                try:
                    self._gripper = RobotiqSocketGripper(host, self.stroke, activate=False)
                except HardwareError as e:
                    log.warning("dry run without the gripper's width: %s", e)
            return
        try:
            self._ctrl = rtde_control.RTDEControlInterface(host, self.rate_hz)
        except Exception as e:  # noqa: BLE001
            raise HardwareError(
                f"cannot take control of the UR at {host} (remote control mode on, no other "
                f"RTDE client?): {e}"
            ) from None
        if gripper:
            self._gripper = RobotiqSocketGripper(host, self.stroke)
        self._thread = threading.Thread(target=self._speedj_loop, name="karl-speedj", daemon=True)
        self._thread.start()

    # -------------------------------------------------------------- the speedJ thread
    def _speedj_loop(self) -> None:
        period = 1.0 / self.rate_hz
        ctrl = self._ctrl
        try:
            while not self._quit.is_set():
                t0 = ctrl.initPeriod()
                with self._lock:
                    qd, moving, stop = self._target.tolist(), self._moving, self._stop_req
                    self._stop_req = False
                if stop:
                    ctrl.speedStop(self.deceleration)
                elif moving:
                    ctrl.speedJ(qd, self.acceleration, period)
                ctrl.waitPeriod(t0)
        except Exception:  # noqa: BLE001 - the thread must never die silently while the arm moves
            log.exception("speedJ thread failed; stopping the arm")
        finally:
            try:
                ctrl.speedStop(self.deceleration)
            except Exception:  # noqa: BLE001
                log.exception("speedStop failed")

    # -------------------------------------------------------------- Robot protocol
    def time(self) -> float:
        return time.monotonic()

    def sleep_until(self, t: float) -> None:
        delay = t - time.monotonic()
        if delay > 0:
            time.sleep(delay)

    def _check(self) -> None:
        if not self._recv.isConnected():
            raise HardwareError(f"lost the RTDE connection to {self.host}")
        if self._thread is not None and not self._thread.is_alive():
            raise HardwareError("the speedJ thread stopped (see the log); the arm was stopped")

    def joint_state(self) -> JointState:
        self._check()
        t = time.monotonic()
        return JointState(
            t, np.asarray(self._recv.getActualQ(), float), np.asarray(self._recv.getActualQd(), float)
        )

    def T_base_flange(self) -> np.ndarray:
        q = np.asarray(self._recv.getActualQ(), float)
        if self._ctrl is None:
            return dh_fk(q[None])[0]
        pose = np.asarray(self._ctrl.getForwardKinematics(q.tolist(), [0.0] * 6), float)
        T_urbase_flange = make_T(pose[:3], rotvec_to_quat(pose[3:]))
        return T_BASE_DHBASE @ T_urbase_flange

    def command_joint_velocity(self, qd: np.ndarray) -> None:
        if self._ctrl is None:
            raise HardwareError("this rtde robot was opened read-only (dry run): it takes no commands")
        self._check()
        qd = check_joint_vector(qd, "qd")
        with self._lock:
            self._target = qd.copy()
            self._moving = True

    def stop(self) -> None:
        with self._lock:
            self._target = np.zeros(6)
            self._moving = False
            self._stop_req = self._ctrl is not None

    def gripper_open(self) -> None:
        if self._gripper is not None and not self.read_only:
            self._gripper.move(0)

    def gripper_close(self) -> None:
        if self._gripper is not None and not self.read_only:
            self._gripper.move(255)

    def gripper_width(self) -> float:
        return self._gripper.width() if self._gripper is not None else self.stroke

    def close(self) -> None:
        self.stop()
        self._quit.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._ctrl is not None:
            try:
                self._ctrl.speedStop(self.deceleration)
                self._ctrl.stopScript()
                self._ctrl.disconnect()
            except Exception:  # noqa: BLE001
                log.exception("closing the RTDE control interface")
        if self._gripper is not None:
            self._gripper.close()
        try:
            self._recv.disconnect()
        except Exception:  # noqa: BLE001
            pass
