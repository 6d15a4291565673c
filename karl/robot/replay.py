"""``karl replay FILE``: run a recorded session's perception, EKF, policy and safety layer offline.

The agent is rebuilt from the session header (object, request, controller and policy, env settings,
camera mount, segmentation targets) and fed the recorded steps (time, joint state, gripper opening,
frame); the safety layer is fed the times and joint angles it checked live (:class:`ReplayRobot`),
with nothing sent.  Every step's commands are compared with the log: the agent's joint speeds,
gripper command and action, and the safety layer's output and rule.  Equal means bit for bit
(``numpy.array_equal``), so a real-robot problem can be reproduced, stepped through and debugged on
any machine.  A policy file must be the one recorded (its SHA-256 is checked).

Not reproduced: stops of the background watchdog thread between two steps (the log shows them as
``fault`` at the next step; replay reports them as mismatches).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from karl.config import from_dict
from karl.errors import KarlError
from karl.robot.record import read_session
from karl.robot.robot import JointState
from karl.robot.safety import SafeRobot, SafetyConfig
from karl.robot.session import _sha256, build_agent


class ReplayRobot:
    """A robot that only answers the safety layer's questions with recorded values (commands are dropped)."""

    name = "replay"
    realtime = False

    def __init__(self) -> None:
        self.t = 0.0
        self.q = np.zeros(6)

    def set(self, t: float, q: np.ndarray) -> None:
        self.t, self.q = float(t), np.asarray(q, float)

    def time(self) -> float:
        return self.t

    def joint_state(self) -> JointState:
        return JointState(self.t, self.q.copy(), np.zeros(6))

    def sleep_until(self, t: float) -> None:
        self.t = max(self.t, float(t))

    def T_base_flange(self) -> np.ndarray:  # pragma: no cover - not used in replay
        raise KarlError("a replayed session has no flange pose")

    def command_joint_velocity(self, qd: np.ndarray) -> None:
        pass

    def gripper_open(self) -> None:
        pass

    def gripper_close(self) -> None:
        pass

    def gripper_width(self) -> float:  # pragma: no cover - widths come from the log
        return float("nan")

    def stop(self) -> None:
        pass

    def close(self) -> None:
        pass


def replay_session(path: str | Path, *, on_step: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Replay a session file; returns the comparison (``identical`` True when every command matched)."""
    s = read_session(path)
    meta, st = s.meta, s.steps
    pol = meta["controller"].get("policy")
    if pol:
        p = Path(pol)
        if not p.is_file():
            raise KarlError(f"the session's policy file {p} is not here; copy it to that path to replay")
        if _sha256(p) != meta["controller"].get("policy_sha256"):
            raise KarlError(f"{p} is not the policy the session ran (its SHA-256 differs)")
    agent = build_agent(meta)
    cfg = from_dict(SafetyConfig, {k: v for k, v in meta["safety"].items() if k != "rules"}, "session safety")
    robot = ReplayRobot()
    safe = SafeRobot(
        robot, cfg, period_s=float(meta["robot"]["period_s"]), dry_run=True, watchdog_thread=False
    )
    rules = list(meta["safety"]["rules"])
    mismatch: dict[str, int] = {"agent_qd": 0, "gripper": 0, "action": 0, "safe_qd": 0, "safe_rule": 0}
    first: int | None = None
    max_diff = 0.0
    n = s.n
    try:
        for k, frame in enumerate(s.frames()):
            step = agent.step(
                float(st["t"][k]), st["q"][k], st["qd"][k], float(st["gripper_width"][k]), frame
            )
            robot.set(st["safe_t"][k], st["safe_q"][k])
            v = safe.command_joint_velocity(step.qd, pose_age_s=step.pose_age_s if agent.registered else None)
            logged_rule = int(st["safe_rule"][k])
            checks = {
                "agent_qd": np.array_equal(step.qd, st["cmd_qd"][k]),
                "gripper": step.gripper == int(st["cmd_gripper"][k]),
                "action": np.array_equal(step.action, st["action"][k]),
                "safe_qd": np.array_equal(v.qd, st["safe_qd"][k]),
                "safe_rule": (v.rule is None and logged_rule < 0)
                or (v.rule is not None and logged_rule >= 0 and rules[logged_rule] == v.rule),
            }
            max_diff = max(max_diff, float(np.max(np.abs(step.qd - st["cmd_qd"][k]))))
            for name, ok in checks.items():
                if not ok:
                    mismatch[name] += 1
                    first = k if first is None else first
            if on_step is not None:
                on_step(k + 1, n)
    finally:
        safe.close()
        agent.perception.close()
    return {
        "session": str(s.path),
        "steps": n,
        "identical": first is None,
        "mismatches": mismatch,
        "first_mismatch_step": first,
        "max_abs_qd_diff": max_diff,
        "recorded_summary": meta.get("summary", {}),
        "object": meta["object"],
        "controller": meta["controller"]["name"],
    }
