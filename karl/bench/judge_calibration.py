"""Calibrating the kinematic judge against the physics judge (``python -m karl.bench.judge_calibration``).

The physics judge (:class:`karl.task.grasp_event.PhysicsJudge`) decides every evaluation; training uses
the cheap :class:`karl.task.grasp_event.KinematicJudge`.  This module measures how well the second stands
in for the first, on the same closures, and fits the kinematic judge's thresholds:

1. :func:`collect` runs episodes with ``judge = "physics"`` (the env then still evaluates the kinematic
   judge) under a controller and records, per finished closure, the physics verdict and reason, the
   configured kinematic judge's verdict, and per closing step the features a cheap judge can use
   (:data:`STEP_FEATURES`: the largest keypoint error on the true pose, the TCP error in the target
   grasp's frame — along the closing axis x, the pad-width axis y and the approach z —, the TCP–object
   relative velocity, the physics-equivalent opening …) plus the object's width at the grasp.
   Controllers (:data:`CONTROLLERS`): PBVS, PBVS with per-episode perturbations (goal offsets, early /
   late closing, drift or standing still while closing, joint-command noise), and the shipped KARL policy
   (deterministic, and sampling its Gaussian as PPO does in training).
   ``BatchedEnv`` has no auto-reset: a slot whose episode ended is reset at once, so every closure
   comes from a live episode; a closure cut short by its episode's end has no physics verdict and is
   dropped (counted as ``unfinished``).
2. :func:`split_by_episode` holds out whole episodes; :func:`fit` grid-searches the rule's thresholds on
   the training part (least disagreements), :func:`evaluate` reports confusion matrices and Wilson 95 %
   intervals on the held-out part, per controller and pooled, for the old and the new rule.

Everything is seeded; ``python -m karl.bench.judge_calibration --json out.json`` reproduces the
numbers quoted in :class:`~karl.task.grasp_event.KinematicJudge` and ``docs/task.md``.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from karl.bench.judge import wilson_interval
from karl.errors import KarlError

#: Controllers :func:`collect` can drive the env with.
CONTROLLERS = ("pbvs", "pbvs_perturbed", "policy", "policy_stochastic")
#: Objects of the default data set.
DEFAULT_OBJECTS = ("cylinder", "soda can", "cereal box", "coffee cup", "milk carton",
                   "proc box 0", "proc cylinder 1", "proc blob 0")
#: Motion mix of the default data set (the final stage's patterns plus the fast one of stages 2–4).
DEFAULT_MOTIONS = {"linear": 0.5, "random": 0.3, "linear_fast": 0.2}
#: Per closing step (columns of :attr:`ClosureSet.steps`).
STEP_FEATURES = ("t", "err_kp", "ex", "ey", "ez", "rot", "vx", "vy", "vz", "speed", "grasp",
                 # TCP pose in the (true, unsymmetrised) object frame: rotation row-major, position
                 "r00", "r01", "r02", "r10", "r11", "r12", "r20", "r21", "r22", "px", "py", "pz",
                 # physics diagnostics: pads touching the object, object released to physics
                 "pads", "released")
#: Maximum closing steps recorded (0.57 s at up to 40 Hz).
MAX_STEPS = 24


# ------------------------------------------------------------------------------- geometry helpers
def grasp_widths(obj, T_obj_grasp: np.ndarray, pad_half_width: float = 0.011,
                 pad_half_length: float = 0.0187) -> tuple[np.ndarray, np.ndarray]:
    """Object width (m) between the pads and the offset (m) of its centre along the closing axis, per grasp.

    Rays along the grasp's closing axis (TCP x) over the pad area (±``pad_half_width`` along y,
    ±``pad_half_length`` along the approach z) find the object's outermost surface on each side; the
    width is the opening at which both pads first touch it, the offset the midpoint's x.  MuJoCo
    ``mj_ray`` on the env's collision model of the object, placed alone high above the scene.
    """
    import mujoco

    from karl.sim.config import SceneConfig
    from karl.sim.scene import build_scene

    model, info = build_scene(obj, SceneConfig(object=obj.name, scene="simple", visual=False))
    data = mujoco.MjData(model)
    oa = info.object_qpos_adr
    lift = np.array([0.0, 0.0, 20.0])
    data.qpos[oa:oa + 3] = lift
    data.qpos[oa + 3:oa + 7] = (1.0, 0.0, 0.0, 0.0)
    mujoco.mj_forward(model, data)
    geomid = np.zeros(1, np.int32)
    G = np.asarray(T_obj_grasp, float)
    widths = np.full(len(G), np.nan)
    centres = np.full(len(G), np.nan)
    reach = 0.3
    for g, T in enumerate(G):
        x, y, z, p = T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3]
        hi, lo = -np.inf, np.inf
        for a in np.linspace(-pad_half_width, pad_half_width, 3):
            for b in np.linspace(-pad_half_length, pad_half_length, 5):
                c = p + a * y + b * z + lift
                d1 = mujoco.mj_ray(model, data, c + reach * x, -x, None, 1, -1, geomid)
                if d1 >= 0:
                    hi = max(hi, reach - d1)
                d2 = mujoco.mj_ray(model, data, c - reach * x, x, None, 1, -1, geomid)
                if d2 >= 0:
                    lo = min(lo, d2 - reach)
        if np.isfinite(hi) and np.isfinite(lo):
            widths[g], centres[g] = hi - lo, 0.5 * (hi + lo)
    return widths, centres


def symmetric_true_pose(T_true: np.ndarray, T_est: np.ndarray, symmetry: int) -> np.ndarray:
    """The true object pose re-expressed by the object's symmetry to lie closest to the estimate
    (as :func:`karl.task.kernels.closure_errors`): 1 = about z, 2 = the estimate's orientation."""
    T = np.array(T_true, float, copy=True)
    if symmetry == 2:
        T[:, :3, :3] = T_est[:, :3, :3]
    elif symmetry == 1:
        M = np.transpose(T_true[:, :3, :3], (0, 2, 1)) @ T_est[:, :3, :3]
        phi = np.arctan2(M[:, 1, 0] - M[:, 0, 1], M[:, 0, 0] + M[:, 1, 1])
        c, s = np.cos(phi), np.sin(phi)
        Rz = np.zeros((len(T), 3, 3))
        Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
        T[:, :3, :3] = T_true[:, :3, :3] @ Rz
    return T


# ------------------------------------------------------------------------------- data set
@dataclass
class ClosureSet:
    """Finished closures with both verdicts and their per-step features.

    ``steps`` (C, MAX_STEPS, F) holds :data:`STEP_FEATURES` per closing step (NaN past the closure's
    last step); the other fields are one entry per closure.
    """

    controller: list[str] = field(default_factory=list)
    object: list[str] = field(default_factory=list)
    episode: list[int] = field(default_factory=list)
    run: list[int] = field(default_factory=list)  # distinct per (controller, object, seed) run
    kin_old: list[bool] = field(default_factory=list)
    phys_ok: list[bool] = field(default_factory=list)
    reason: list[str] = field(default_factory=list)
    width: list[float] = field(default_factory=list)
    centre: list[float] = field(default_factory=list)
    dt: list[float] = field(default_factory=list)
    steps: list[np.ndarray] = field(default_factory=list)
    shadow: list[int] = field(default_factory=list)  # verdict of a perturbed physics twin: 1, 0, −1 unknown/none
    unfinished: int = 0

    def __len__(self) -> int:
        return len(self.phys_ok)

    def extend(self, other: "ClosureSet") -> None:
        for k in ("controller", "object", "episode", "run", "kin_old", "phys_ok", "reason", "width", "centre",
                  "dt", "steps", "shadow"):
            getattr(self, k).extend(getattr(other, k))
        self.unfinished += other.unfinished

    def arrays(self) -> dict[str, np.ndarray]:
        return {
            "controller": np.array(self.controller), "object": np.array(self.object),
            "episode": np.array(self.episode, int), "run": np.array(self.run, int),
            "kin_old": np.array(self.kin_old, bool), "phys_ok": np.array(self.phys_ok, bool),
            "reason": np.array(self.reason), "width": np.array(self.width), "centre": np.array(self.centre),
            "dt": np.array(self.dt), "shadow": np.array(self.shadow, int),
            "steps": np.stack(self.steps) if self.steps else np.zeros((0, MAX_STEPS, len(STEP_FEATURES))),
        }

    def save(self, path) -> None:
        np.savez_compressed(path, unfinished=self.unfinished, **self.arrays())

    @classmethod
    def load(cls, path) -> "ClosureSet":
        z = np.load(path, allow_pickle=False)
        out = cls(unfinished=int(z["unfinished"]))
        for k in ("controller", "object", "reason"):
            getattr(out, k).extend(str(v) for v in z[k])
        for k in ("episode", "run", "shadow"):
            if k in z:
                getattr(out, k).extend(int(v) for v in z[k])
        for k in ("kin_old", "phys_ok"):
            getattr(out, k).extend(bool(v) for v in z[k])
        for k in ("width", "centre", "dt"):
            getattr(out, k).extend(float(v) for v in z[k])
        out.steps.extend(np.asarray(z["steps"]))
        return out


class _Recorder:
    """Hooks one env's judges: per-step features at every kinematic ``observe``, verdicts at the physics
    judge's ``closure_holds`` / ``hold_verdict``.  Wraps the instances' methods, nothing else."""

    def __init__(self, env, widths: np.ndarray, centres: np.ndarray, shadow_sigma: float = 0.0,
                 seed: int = 0) -> None:
        self.env = env
        self.widths, self.centres = widths, centres
        n = env.n
        self.buf = np.full((n, MAX_STEPS, len(STEP_FEATURES)), np.nan)
        self.k = np.zeros(n, int)
        self.pending: dict[int, dict] = {}  # closures that passed the closure test, waiting for the hold
        self.done: list[dict] = []
        kj, pj = env.kin_judge, env.phys_judge
        observe, holds, verdict, begin = kj.observe, pj.closure_holds, pj.hold_verdict, kj.begin

        def rec_begin(idx, *a, **k):
            idx = np.asarray(idx).reshape(-1)
            self.buf[idx] = np.nan
            self.k[idx] = 0
            for i in idx.tolist():
                self.pending.pop(int(i), None)
            return begin(idx, *a, **k)

        def rec_observe(closing, err_true, rel_speed, *a, **k):
            self._observe(np.asarray(closing, bool), np.asarray(err_true, float))
            return observe(closing, err_true, rel_speed, *a, **k)

        def rec_holds(i):
            ok = holds(i)
            r = self._record(i)
            if self.shadow_sigma > 0:
                self._shadow_closure(i)
            if ok:
                self.pending[i] = r
            else:
                r["phys_ok"], r["reason"] = False, pj.reasons.get(i, "")
                r["shadow"] = self._shadow_verdict(i, False)
                self.done.append(r)
            return ok

        def rec_verdict(i):
            ok = verdict(i)
            r = self.pending.pop(i, None)
            if r is not None:
                r["phys_ok"], r["reason"] = bool(ok), pj.reasons.get(i, "")
                r["shadow"] = self._shadow_verdict(i, True)
                self.done.append(r)
            return ok

        kj.begin, kj.observe, pj.closure_holds, pj.hold_verdict = rec_begin, rec_observe, rec_holds, rec_verdict
        self.shadow_sigma = shadow_sigma
        self.shadow: dict[int, list] = {}  # i -> [session, object offset, z start, closure verdict]
        if shadow_sigma > 0:
            self._hook_shadow(pj, np.random.default_rng(seed))

    def _hook_shadow(self, pj, rng) -> None:
        """A second physics session per closure, its object shifted by ``N(0, shadow_sigma²)`` per axis:
        how often sub-millimetre differences flip the physics verdict (the noise floor of any judge)."""
        from karl.sim.grasp_physics import judge_hold

        begin, advance, end = pj.begin, pj.advance, pj.end

        def sh_begin(i, q, qvel, p_obj, q_obj, v_obj, w_obj):
            begin(i, q, qvel, p_obj, q_obj, v_obj, w_obj)
            d = rng.normal(size=3) * self.shadow_sigma
            self.shadow[i] = [pj.world.begin(q, qvel, np.asarray(p_obj) + d, q_obj, v_obj, w_obj), d,
                              float(p_obj[2] + d[2]), None]

        def sh_advance(i, q_next, dt, close, p_obj, q_obj, v_obj, w_obj):
            sh = self.shadow.get(i)
            if sh is not None:
                sh[0].advance(q_next, dt, close, np.asarray(p_obj) + sh[1], q_obj, v_obj, w_obj)
            return advance(i, q_next, dt, close, p_obj, q_obj, v_obj, w_obj)

        def sh_end(i):
            self.shadow.pop(i, None)
            return end(i)

        pj.begin, pj.advance, pj.end = sh_begin, sh_advance, sh_end
        self._judge_hold = judge_hold

    def _shadow_closure(self, i: int) -> None:
        sh = self.shadow.get(i)
        if sh is not None:
            st = sh[0].state()
            sh[3] = bool(self._judge_hold(st, st.object_height - 1.0, None).held)

    def _shadow_verdict(self, i: int, at_hold: bool) -> int:
        """1 / 0: the shadow session's verdict; −1: unknown (the real closure failed, the shadow's did not)."""
        sh = self.shadow.get(i)
        if sh is None or sh[3] is None:
            return -1
        if not sh[3]:
            return 0
        if not at_hold:
            return -1
        return int(self._judge_hold(sh[0].state(), sh[2], None).held)

    def _observe(self, closing: np.ndarray, err_true: np.ndarray) -> None:
        env = self.env
        e = np.flatnonzero(closing)
        if e.size == 0:
            return
        T_true = symmetric_true_pose(env.T_world_obj_true[e], env.T_world_obj_est[e], env._symmetry)
        G = T_true @ env.T_obj_target[e]  # target grasp (TCP frame) on the true pose, world
        T_tcp = env.T_world_tcp()[e]
        R = G[:, :3, :3]
        Rt = np.transpose(R, (0, 2, 1))
        e_pos = np.einsum("nij,nj->ni", Rt, T_tcp[:, :3, 3] - G[:, :3, 3])
        R_rel = Rt @ T_tcp[:, :3, :3]
        rot = np.arccos(np.clip((np.trace(R_rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0))
        v_rel = np.einsum("nij,nj->ni", Rt, env._v_tcp[e] - env.motion.v_world[e])
        k = np.minimum(self.k[e], MAX_STEPS - 1)
        Tt = env.T_world_obj_true[e]
        Rto = np.transpose(Tt[:, :3, :3], (0, 2, 1))
        R_obj_tcp = Rto @ T_tcp[:, :3, :3]
        p_obj_tcp = np.einsum("nij,nj->ni", Rto, T_tcp[:, :3, 3] - Tt[:, :3, 3])
        pj = env.phys_judge
        phys = np.array([[s.pads_in_contact, s.released] for s in (pj.state(int(i)) for i in e)], float)
        row = np.column_stack([env.phase_t[e], err_true[e], e_pos, rot, v_rel, np.linalg.norm(v_rel, axis=1),
                               env.grasp_idx[e].astype(float), R_obj_tcp.reshape(-1, 9), p_obj_tcp, phys])
        self.buf[e, k] = row
        self.k[e] += 1

    def _record(self, i: int) -> dict:
        env = self.env
        g = int(env.grasp_idx[i])
        return {"episode": int(env.episode_index[i]), "kin_old": bool(env.kin_judge.ok[i]),
                "width": float(self.widths[g]), "centre": float(self.centres[g]), "steps": self.buf[i].copy()}

    def drop(self, idx: np.ndarray) -> int:
        """Slots being reset: their pending closures never get a verdict; returns how many."""
        n = 0
        for i in np.asarray(idx).reshape(-1).tolist():
            n += self.pending.pop(int(i), None) is not None
        return n


class _PerturbedPBVS:
    """PBVS with perturbations, redrawn whenever a slot starts an episode or a closure of it failed.

    * goal offset in the grasp frame, ``o ~ N(0, σ²I)`` with σ = 0 (¼ of the draws), 0.75, 1.5 or 2.5 cm;
    * closing early or late: ``close_dist ~ U(0.4, 5) cm``, ``close_angle ~ U(0.1, 0.4) rad``;
    * while closing: keep servoing (½), hold the arm still (¼: the object moves away at its speed), or
      servo a goal drifting at ``U(0, 15) cm/s`` in a random direction of the grasp frame (¼);
    * joint-command noise ``N(0, σ_q²)`` on the arm action, ``σ_q ~ U(0, 0.08)`` (action units, ×1.05 rad/s).
    """

    def __init__(self, n: int, seed: int) -> None:
        from karl.control.pbvs import PBVSController

        self.pbvs = PBVSController()
        self.rng = np.random.default_rng(seed)
        self.n = n
        self.offset = np.zeros((n, 3))
        self.close_dist = np.full(n, 0.012)
        self.close_angle = np.full(n, 0.15)
        self.mode = np.zeros(n, int)
        self.drift = np.zeros((n, 3))
        self.noise = np.zeros(n)
        self.redraw(np.arange(n))

    def redraw(self, idx: np.ndarray) -> None:
        idx = np.asarray(idx, int).reshape(-1)
        k, rng = idx.size, self.rng
        sigma = rng.choice([0.0, 0.0075, 0.015, 0.025], size=k)
        self.offset[idx] = rng.normal(size=(k, 3)) * sigma[:, None]
        self.close_dist[idx] = rng.uniform(0.004, 0.05, k)
        self.close_angle[idx] = rng.uniform(0.1, 0.4, k)
        self.mode[idx] = rng.choice([0, 0, 1, 2], size=k)
        d = rng.normal(size=(k, 3))
        self.drift[idx] = d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(0.0, 0.15, k)[:, None]
        self.noise[idx] = rng.uniform(0.0, 0.08, k)

    def __call__(self, env, obs) -> np.ndarray:
        from karl.task.grasp_event import PHASE_CLOSING, PHASE_REOPENING

        closing = env.phase == PHASE_CLOSING
        failed = (env.phase == PHASE_REOPENING) & (env.phase_t < 0.5 * env.cfg.dt)  # just failed: a new attempt
        if failed.any():
            self.redraw(np.flatnonzero(failed))
        off = self.offset.copy()
        dr = closing & (self.mode == 2)
        off[dr] += self.drift[dr] * env.phase_t[dr, None]
        T_off = np.tile(np.eye(4), (env.n, 1, 1))
        T_off[:, :3, 3] = off
        proxy = _TargetProxy(env, env.T_obj_target @ T_off)
        a = self.pbvs.act(proxy)
        # closing rule per env (PBVS's own test with this env's thresholds)
        T_tcp = env.T_world_tcp()
        T_goal = env.T_world_obj_est @ proxy.T_obj_target
        dist = np.linalg.norm(T_goal[:, :3, 3] - T_tcp[:, :3, 3], axis=1)
        R_err = T_goal[:, :3, :3] @ np.swapaxes(T_tcp[:, :3, :3], 1, 2)
        ang = np.arccos(np.clip((np.trace(R_err, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0))
        a[:, 6] = np.where((dist < self.close_dist) & (ang < self.close_angle), 1.0, -1.0)
        a[:, :6] += self.rng.normal(size=(env.n, 6)) * self.noise[:, None]
        still = closing & (self.mode == 1)
        a[still, :6] = 0.0
        return np.clip(a, -1.0, 1.0)


class _TargetProxy:
    """The env as PBVS sees it, with another target grasp."""

    def __init__(self, env, T_obj_target: np.ndarray) -> None:
        self._env = env
        self.T_obj_target = T_obj_target

    def __getattr__(self, name):
        return getattr(self._env, name)


def _controller(name: str, cfg, n: int, seed: int):
    """``(act(env, obs), cfg, on_reset(idx) or None)`` for a controller of :data:`CONTROLLERS`."""
    if name == "pbvs":
        from karl.control.pbvs import PBVSController

        pbvs = PBVSController()
        return (lambda env, obs: pbvs.act(env)), cfg, None
    if name == "pbvs_perturbed":
        c = _PerturbedPBVS(n, seed)
        return c, cfg, c.redraw
    if name in ("policy", "policy_stochastic"):
        import torch

        from karl.assets import policy_path
        from karl.control.policy import KarlPolicy
        from karl.eval.stage_eval import method_settings

        pol = KarlPolicy.load(policy_path("karl"))
        cfg = method_settings(cfg, pol.meta, pol.obs_layout)
        if name == "policy":
            return (lambda env, obs: pol.act(obs)), cfg, None
        torch.manual_seed(seed)

        def act(env, obs):
            with torch.no_grad():
                x = torch.as_tensor(pol.normalize(np.atleast_2d(obs)))
                a = pol.net._predict(x, deterministic=False).numpy()
            return np.clip(a, -1.0, 1.0)

        return act, cfg, None
    raise KarlError(f"unknown controller {name!r}: use one of {', '.join(CONTROLLERS)}")


def base_config(motions: dict[str, float] | None = None):
    """The final curriculum stage's env (W_KARL, 20 Hz, random start, blackouts), physics judge,
    with ``motions`` (default :data:`DEFAULT_MOTIONS`)."""
    from karl.control.curriculum import load_curriculum

    cfg = load_curriculum("karl").stage(5).env_config()
    return cfg.replace(judge="physics", motions=dict(motions or DEFAULT_MOTIONS))


def collect(controller: str, obj: str, episodes: int, *, seed: int = 0, n_envs: int = 32, cfg=None,
            run: int = 0, row: int = 0, shadow_sigma: float = 0.0) -> ClosureSet:
    """Finished closures of episodes 0 … ``episodes``−1 of ``(seed, row)`` on ``obj`` under ``controller``."""
    from karl.task.env import BatchedEnv

    cfg = (cfg or base_config()).replace(object=obj, judge="physics")
    n = max(1, min(n_envs, episodes))
    act, cfg, on_reset = _controller(controller, cfg, n, seed)
    env = BatchedEnv(n, cfg, seed=seed, row=row)
    widths, centres = grasp_widths(env.obj, env.T_obj_grasp)
    rec = _Recorder(env, widths, centres, shadow_sigma, seed)
    active = np.ones(n, bool)
    unfinished = 0
    obs = env._obs.copy()
    try:
        while active.any():
            a = np.asarray(act(env, obs), float).copy()
            a[~active, :6] = 0.0
            a[~active, 6] = -1.0
            r = env.step(a)
            fin = np.flatnonzero((r.terminated | r.truncated) & active)
            if fin.size:
                unfinished += rec.drop(fin)
                unfinished += int(np.sum(env.phase[fin] == 1))  # still closing when the episode ended
                more = fin[: max(0, episodes - env._next_episode)]
                active[np.setdiff1d(fin, more)] = False
                env.reset(fin)
                if on_reset is not None:
                    on_reset(fin)
            obs = env._obs.copy()
    finally:
        env.close()
    out = ClosureSet(unfinished=unfinished)
    for r in rec.done:
        if r["episode"] >= episodes:
            continue
        out.controller.append(controller)
        out.object.append(obj)
        out.episode.append(r["episode"])
        out.run.append(run)
        out.kin_old.append(r["kin_old"])
        out.phys_ok.append(r["phys_ok"])
        out.reason.append(r["reason"])
        out.width.append(r["width"])
        out.centre.append(r["centre"])
        out.dt.append(cfg.dt)
        out.steps.append(r["steps"])
        out.shadow.append(int(r.get("shadow", -1)))
    return out


def build_dataset(controllers=CONTROLLERS, objects=DEFAULT_OBJECTS, episodes: int = 64, *, seed: int = 0,
                  n_envs: int = 32, motions: dict[str, float] | None = None, shadow_sigma: float = 0.0,
                  on_progress=None) -> ClosureSet:
    """:func:`collect` for every controller × object: episodes 0 … ``episodes``−1 of ``(seed, row)``
    with row = the object's index in ``objects`` (every controller meets the same episodes)."""
    cfg = base_config(motions)
    out = ClosureSet()
    for ci, c in enumerate(controllers):
        for oi, o in enumerate(objects):
            t = time.perf_counter()
            part = collect(c, o, episodes, seed=seed, n_envs=n_envs, cfg=cfg, run=100 * CONTROLLERS.index(c) + oi,
                           row=oi, shadow_sigma=shadow_sigma)
            out.extend(part)
            if on_progress:
                on_progress(f"{c:18s} {o:16s} closures {len(part):4d} unfinished {part.unfinished:3d} "
                            f"physics pass {np.mean(part.phys_ok) if len(part) else float('nan'):.2f} "
                            f"({time.perf_counter() - t:.0f} s)")
    return out
