"""Physics verification of grasp candidates in MuJoCo: close, lift, shake, check the object is still held.

One **trial** on the :class:`~karl.grasping.gripper_rig.GripperRig` (gripper fixed, world =
gripper base frame; gravity stands in for the gripper's motion, see the rig's docstring):

1. the object floats at the grasp pose (gravity off), the fingers pre-shaped to
   ``width + 2 * pre_clearance``;
2. **close**: the position target ramps to fully closed at the 2F-85's closing speed
   (``gripper.speed``); the actuator's force limit (``gripper.force``) sets the grip force;
   ``squeeze_time`` lets it settle;
3. **lift**: gravity (the object's −z in its upright pose, expressed in the gripper frame)
   ramps in over ``lift_time`` together with an upward lift acceleration ``lift_accel``,
   then ``hold_time`` at 1 g;
4. **shake**: for ``shake_time`` an extra acceleration of amplitude ``shake_accel`` at
   ``shake_freq`` along three phase-shifted axes of the gripper frame;
5. **held** when the fingers did not close past ``hold_min_opening``
   (:func:`karl.grasping.outcome.grasp_held`, the same test the controller uses), both pads
   still touch the object, and the object moved less than ``max_drift`` relative to the
   gripper since the end of the squeeze.

``verify_grasps`` runs one nominal trial per candidate plus ``n_perturbed`` trials with the
TCP perturbed by up to ``perturb_pos`` per axis and ``perturb_rot_deg`` about a random axis.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np

from karl.geometry import make_T, rotvec_to_quat
from karl.grasping.gripper_rig import GripperRig
from karl.grasping.outcome import grasp_held


@dataclass(frozen=True)
class VerifyConfig:
    """Trial schedule and pass criteria (s, m, m/s², Hz, deg)."""

    pre_clearance: float = 0.008
    squeeze_time: float = 0.08
    lift_time: float = 0.10
    lift_accel: float = 3.0
    hold_time: float = 0.10
    shake_time: float = 0.40
    shake_accel: float = 6.0
    shake_freq: float = 3.0
    max_drift: float = 0.015
    n_perturbed: int = 4
    perturb_pos: float = 0.005
    perturb_rot_deg: float = 5.0
    gravity: float = 9.81


@dataclass(frozen=True)
class TrialResult:
    """Outcome of one trial."""

    held: bool
    opening: float  # m, at the end
    drift: float  # m, object displacement relative to the gripper after the squeeze
    drift_rot_deg: float
    pad_contacts: int  # 0, 1 or 2


@dataclass(frozen=True)
class VerifyResult:
    """Per-candidate verification results (G candidates, 1 + n_perturbed trials each)."""

    held: np.ndarray  # (G,) bool: nominal trial held
    trials_held: np.ndarray  # (G,) int: held trials out of ``trials``
    trials: np.ndarray  # (G,) int: trials run (1 for a nominal failure, else 1 + n_perturbed)
    drift: np.ndarray  # (G,) m, nominal trial
    opening: np.ndarray  # (G,) m, nominal trial

    @property
    def hold_fraction(self) -> np.ndarray:
        return self.trials_held / np.maximum(self.trials, 1)


def perturb(T_obj_grasp: np.ndarray, rng: np.random.Generator, pos: float, rot_deg: float) -> np.ndarray:
    """A grasp pose with uniform ±``pos`` per axis (m) and up to ``rot_deg`` about a random axis."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    ang = np.deg2rad(rot_deg) * rng.uniform(-1, 1)
    dT = make_T(rng.uniform(-pos, pos, 3), rotvec_to_quat(axis * ang))
    return T_obj_grasp @ dT


def run_trial(rig: GripperRig, T_obj_grasp: np.ndarray, width: float, cfg: VerifyConfig) -> TrialResult:
    """One close-lift-shake trial of grasp ``T_obj_grasp`` on object width ``width`` (m)."""
    m, d = rig.model, rig.data
    geo, gcfg = rig.geo, rig.robot_cfg.gripper
    dt = m.opt.timestep
    T_wo = rig.T_world_obj(T_obj_grasp)
    s0 = float(rig.slide_for_opening(min(geo.max_opening, width + 2 * cfg.pre_clearance)))
    rig.set_state(T_wo, s0)
    # object's "down" in the gripper frame (the object stands upright in the world)
    g_dir = T_wo[:3, :3] @ np.array([0.0, 0.0, -1.0])
    travel = geo.slide_travel
    rate = gcfg.speed / (2 * abs(rig._slide_dir[0]))  # slide m/s for the opening speed
    t_close = (travel - s0) / rate
    # --- close and squeeze (no gravity)
    m.opt.gravity[:] = 0.0
    n_close = int(np.ceil((t_close + cfg.squeeze_time) / dt))
    for k in range(n_close):
        d.ctrl[rig.actuators] = min(travel, s0 + rate * (k + 1) * dt)
        mujoco.mj_step(m, d)
    T_ref = rig.object_pose()
    # --- lift: gravity plus lift acceleration ramp in, then hold at 1 g
    n_lift = int(np.ceil(cfg.lift_time / dt))
    for k in range(n_lift):
        a = (k + 1) / n_lift
        m.opt.gravity[:] = a * (cfg.gravity + cfg.lift_accel) * g_dir
        mujoco.mj_step(m, d)
    m.opt.gravity[:] = cfg.gravity * g_dir
    for _ in range(int(np.ceil(cfg.hold_time / dt))):
        mujoco.mj_step(m, d)
    # --- shake along three phase-shifted gripper axes
    w = 2 * np.pi * cfg.shake_freq
    phase = np.array([0.0, 2 * np.pi / 3, 4 * np.pi / 3])
    n_shake = int(np.ceil(cfg.shake_time / dt))
    for k in range(n_shake):
        t = (k + 1) * dt
        env = min(1.0, t / 0.05, (cfg.shake_time - t) / 0.05 + 1e-9)  # soft start/stop
        m.opt.gravity[:] = cfg.gravity * g_dir + env * cfg.shake_accel * np.sin(w * t + phase)
        mujoco.mj_step(m, d)
    m.opt.gravity[:] = cfg.gravity * g_dir
    for _ in range(int(np.ceil(0.05 / dt))):
        mujoco.mj_step(m, d)
    mujoco.mj_forward(m, d)
    T_end = rig.object_pose()
    drift = float(np.linalg.norm(T_end[:3, 3] - T_ref[:3, 3]))
    dR = T_ref[:3, :3].T @ T_end[:3, :3]
    drift_rot = float(np.rad2deg(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
    opening = rig.opening()
    pads = rig.pad_contacts()
    ok = bool(grasp_held(opening, gcfg.hold_min_opening)) and bool(pads.all()) and drift < cfg.max_drift
    ok = ok and bool(np.all(np.isfinite(d.qpos)))
    m.opt.gravity[:] = 0.0
    return TrialResult(ok, opening, drift, drift_rot, int(pads.sum()))


def verify_grasps(
    rig: GripperRig,
    T_obj_grasp: np.ndarray,
    width: np.ndarray,
    cfg: VerifyConfig | None = None,
    rng: np.random.Generator | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> VerifyResult:
    """Verify grasps (G, 4, 4) with object widths (G,): one nominal + ``n_perturbed`` perturbed trials each.

    Perturbed trials run only for grasps whose nominal trial held.
    """
    cfg = cfg or VerifyConfig()
    rng = rng or np.random.default_rng(0)
    G = len(T_obj_grasp)
    held = np.zeros(G, bool)
    trials = np.zeros(G, int)
    n_run = np.ones(G, int)
    drift = np.full(G, np.nan)
    opening = np.full(G, np.nan)
    for i in range(G):
        r = run_trial(rig, T_obj_grasp[i], float(width[i]), cfg)
        held[i], drift[i], opening[i] = r.held, r.drift, r.opening
        trials[i] = int(r.held)
        if r.held:
            for _ in range(cfg.n_perturbed):
                Tp = perturb(T_obj_grasp[i], rng, cfg.perturb_pos, cfg.perturb_rot_deg)
                trials[i] += int(run_trial(rig, Tp, float(width[i]), cfg).held)
            n_run[i] += cfg.n_perturbed
        if progress is not None:
            progress(i + 1, G)
    return VerifyResult(held, trials, n_run, drift, opening)


def hold_rate(
    rig: GripperRig,
    T_obj_grasp: np.ndarray,
    width: np.ndarray,
    n_trials: int,
    rng: np.random.Generator,
    cfg: VerifyConfig | None = None,
) -> np.ndarray:
    """Fraction (G,) of ``n_trials`` fresh perturbed trials (±perturb_pos, ±perturb_rot_deg) that hold."""
    cfg = cfg or VerifyConfig()
    out = np.zeros(len(T_obj_grasp))
    for i, (T, w) in enumerate(zip(T_obj_grasp, width)):
        ok = [run_trial(rig, perturb(T, rng, cfg.perturb_pos, cfg.perturb_rot_deg), float(w), cfg).held
              for _ in range(n_trials)]
        out[i] = np.mean(ok)
    return out


__all__ = ["TrialResult", "VerifyConfig", "VerifyResult", "hold_rate", "perturb", "run_trial", "verify_grasps"]
