"""Calibrating the kinematic judge against the physics judge (``python -m karl.bench.judge_calibration``).

The physics judge (:class:`karl.task.grasp_event.PhysicsJudge`) decides every evaluation; training uses
the cheap :class:`karl.task.grasp_event.KinematicJudge`.  This module measures how well the second stands
in for the first, on the same closures, and fits the thresholds of its ``contact`` rule:

1. :func:`collect` runs episodes with ``judge = "physics"`` (the env then still evaluates the kinematic
   judge online) under a controller and records, per finished closure, the physics verdict and reason,
   the env's own kinematic verdict, the object's width at the grasp and, per closing step
   (:data:`STEP_FEATURES`), the largest keypoint error on the true pose, the TCP error and the TCP–object
   relative velocity in the target grasp's frame (x closing axis, y across the pads, z approach), the TCP
   pose in the true object frame (what the contact rule reads) and physics diagnostics (pads touching,
   object released).  Controllers (:data:`CONTROLLERS`): PBVS, PBVS with perturbations (goal offsets,
   early / late closing, drift or standing still while closing, joint-command noise, redrawn per episode and
   after each failed closure), and the shipped KARL policy (deterministic, and sampling its Gaussian as PPO
   does in training).  ``BatchedEnv`` has no auto-reset: a slot whose episode ended is reset at once, so
   every closure comes from a live episode; a closure cut short by its episode's end has no physics verdict
   and is dropped (counted as ``unfinished``).  ``--shadow-sigma`` also runs every closure a second time in
   physics with the object shifted by a fraction of a millimetre: the physics judge's own repeatability.
2. :func:`contact_features` replays the contact rule's measurements on the recorded poses with the judge's
   own functions; :func:`split_by_episode` holds out the odd episodes; :func:`fit` grid-searches the
   thresholds (:data:`FIT_GRID`) on the even ones (least disagreement, every controller weighing the same);
   :func:`calibrate` reports confusion matrices with Wilson 95 % intervals, per controller and pooled, for
   the ``keypoints`` rule (before), the shipped thresholds, the env's online verdicts and the refit.

Data sets are cached per controller (``--data-dir``; an existing ``<controller>.npz`` is reused), so the
collection can run one controller per call (each is a few minutes on two cores)::

    for c in pbvs pbvs_perturbed policy policy_stochastic; do
        python -m karl.bench.judge_calibration --controllers $c --collect-only; done
    python -m karl.bench.judge_calibration --json judge_calibration.json

Everything is seeded: the default ``--seed 1`` reproduces the numbers quoted in
:class:`~karl.task.grasp_event.KinematicJudge` and ``docs/task.md``, ``--seed 0`` the data set the shipped
thresholds were fitted on.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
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


def symmetric_true_pose(T_true: np.ndarray, T_est: np.ndarray, symmetry) -> np.ndarray:
    """The true object poses (k, 4, 4) re-expressed by each object's symmetry to lie closest to the estimate
    (as :func:`karl.task.kernels.closure_errors`): ``symmetry`` one code or (k,) codes, one per env
    (:data:`karl.task.kernels.SYMMETRY_CODES`: 1 = about z, 2 = the estimate's orientation, 0 = none)."""
    T = np.array(T_true, float, copy=True)
    sym = np.broadcast_to(np.asarray(symmetry, np.int64), (len(T),))
    two, one = sym == 2, sym == 1
    T[two, :3, :3] = T_est[two, :3, :3]
    if one.any():
        R_true = T_true[one, :3, :3]
        M = np.transpose(R_true, (0, 2, 1)) @ T_est[one, :3, :3]
        phi = np.arctan2(M[:, 1, 0] - M[:, 0, 1], M[:, 0, 0] + M[:, 1, 1])
        c, s = np.cos(phi), np.sin(phi)
        Rz = np.zeros((len(phi), 3, 3))
        Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
        T[one, :3, :3] = R_true @ Rz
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
    kin_env: list[bool] = field(default_factory=list)
    phys_ok: list[bool] = field(default_factory=list)
    reason: list[str] = field(default_factory=list)
    width: list[float] = field(default_factory=list)
    centre: list[float] = field(default_factory=list)
    dt: list[float] = field(default_factory=list)
    steps: list[np.ndarray] = field(default_factory=list)
    shadow: list[int] = field(default_factory=list)  # a perturbed physics twin's verdict: 1, 0, −1 unknown
    unfinished: int = 0

    def __len__(self) -> int:
        return len(self.phys_ok)

    def extend(self, other: "ClosureSet") -> None:
        for k in ("controller", "object", "episode", "run", "kin_env", "phys_ok", "reason", "width", "centre",
                  "dt", "steps", "shadow"):
            getattr(self, k).extend(getattr(other, k))
        self.unfinished += other.unfinished

    def arrays(self) -> dict[str, np.ndarray]:
        return {
            "controller": np.array(self.controller), "object": np.array(self.object),
            "episode": np.array(self.episode, int), "run": np.array(self.run, int),
            "kin_env": np.array(self.kin_env, bool), "phys_ok": np.array(self.phys_ok, bool),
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
        for k in ("kin_env", "phys_ok"):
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

        kj.begin, kj.observe = rec_begin, rec_observe
        pj.closure_holds, pj.hold_verdict = rec_holds, rec_verdict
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
        """1 / 0: the shadow session's verdict; −1: unknown (the real closure failed, the shadow's not)."""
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
        T_true = symmetric_true_pose(env.T_world_obj_true[e], env.T_world_obj_est[e], env.symmetry[e])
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
        return {"episode": int(env.episode_index[i]), "kin_env": bool(env.kin_judge.ok[i]),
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
        # just failed: a new attempt, new perturbations
        failed = (env.phase == PHASE_REOPENING) & (env.phase_t < 0.5 * env.cfg.dt)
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
        out.kin_env.append(r["kin_env"])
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
            part = collect(c, o, episodes, seed=seed, n_envs=n_envs, cfg=cfg,
                           run=100 * CONTROLLERS.index(c) + oi, row=oi, shadow_sigma=shadow_sigma)
            out.extend(part)
            if on_progress:
                on_progress(f"{c:18s} {o:16s} closures {len(part):4d} unfinished {part.unfinished:3d} "
                            f"physics pass {np.mean(part.phys_ok) if len(part) else float('nan'):.2f} "
                            f"({time.perf_counter() - t:.0f} s)")
    return out


# ------------------------------------------------------------------------------- replaying the rules
def _col(steps: np.ndarray, name: str) -> np.ndarray:
    return steps[..., STEP_FEATURES.index(name)]


def keypoint_verdicts(cs: ClosureSet, close_distance: float = 0.025,
                      max_rel_speed: float = 0.08) -> np.ndarray:
    """The ``keypoints`` rule (the first milestone's judge) on the recorded closing steps."""
    S = cs.arrays()["steps"]
    valid = ~np.isnan(_col(S, "t"))
    good = (_col(S, "err_kp") < close_distance) & (_col(S, "speed") < max_rel_speed)
    return np.all(good | ~valid, axis=1)


def contact_features(cs: ClosureSet) -> dict[str, np.ndarray]:
    """What the ``contact`` rule measures at every recorded closing step, threshold-free (so a grid search
    only re-runs :func:`contact_verdicts`): finger penetration at the first step, pad opening, reach,
    alignment and patch of both pads — by the judge's own functions (:mod:`karl.task.grasp_event`)."""
    from karl.task.grasp_event import (
        contact_model, finger_penetration, pad_contacts, pad_geometry, pad_opening,
    )

    a = cs.arrays()
    S = a["steps"]
    C, T = S.shape[:2]
    valid = ~np.isnan(_col(S, "t"))
    pads = pad_geometry()
    pose = np.zeros((C, T, 4, 4))
    rot = np.stack([_col(S, f"r{i}{j}") for i in range(3) for j in range(3)], -1)
    pose[..., :3, :3] = rot.reshape(C, T, 3, 3)
    pose[..., :3, 3] = np.stack([_col(S, n) for n in ("px", "py", "pz")], -1)
    pose[..., 3, 3] = 1.0
    opening = pad_opening(pads, np.nan_to_num(_col(S, "t")) + a["dt"][:, None])
    out = {"valid": valid, "opening": opening, "pen": np.zeros(C), "reach": np.full((C, T, 2), -1.0),
           "align": np.zeros((C, T, 2)), "patch": np.zeros((C, T, 2)),
           "hold_min_opening": pads.hold_min_opening}
    models = {}
    for name in np.unique(a["object"]):
        models[name] = contact_model(_object_spec(str(name)))
    for name, model in models.items():
        rows = np.flatnonzero(a["object"] == name)
        out["pen"][rows] = finger_penetration(model, pose[rows, 0], pads)
        m = valid[rows]
        r, k = np.nonzero(m)
        reach, align, patch = pad_contacts(model, pose[rows[r], k], opening[rows[r], k], pads)
        out["reach"][rows[r], k], out["align"][rows[r], k], out["patch"][rows[r], k] = reach, align, patch
    return out


def _object_spec(name: str):
    from karl.grasping import load_target

    return load_target(name)


def contact_verdicts(feat: dict[str, np.ndarray], th) -> np.ndarray:
    """The ``contact`` rule with thresholds ``th`` (:class:`~karl.task.grasp_event.ContactThresholds`) on
    :func:`contact_features` — step by step as :meth:`KinematicJudge.observe` decides."""
    from karl.task.grasp_event import contact_step

    valid, opening = feat["valid"], feat["opening"]
    C, T = valid.shape
    ok = np.zeros(C, bool)
    decided = feat["pen"] > th.max_penetration
    touched = np.zeros((C, 2), bool)
    for k in range(T):
        e = np.flatnonzero(valid[:, k] & ~decided)
        if e.size == 0:
            continue
        t = touched[e]
        d, g = contact_step(t, feat["reach"][e, k], feat["align"][e, k], feat["patch"][e, k], opening[e, k],
                            th, feat["hold_min_opening"])
        touched[e] = t
        decided[e] |= d
        ok[e] = g
    return ok


# ------------------------------------------------------------------------------- agreement and fit
def split_by_episode(cs: ClosureSet) -> np.ndarray:
    """True for the closures of the training half: even episode numbers (every closure of one episode,
    retries included, falls on one side; every controller and object meets the same episodes)."""
    return np.asarray(cs.episode, int) % 2 == 0


def confusion(kin: np.ndarray, phys: np.ndarray) -> dict[str, Any]:
    """Confusion matrix of two verdict arrays and the disagreement with its 95 % Wilson interval."""
    kin, phys = np.asarray(kin, bool), np.asarray(phys, bool)
    n = int(kin.size)
    dis = int(np.sum(kin != phys))
    lo, hi = wilson_interval(dis, n)
    return {
        "closures": n, "disagree": dis, "disagreement_pct": 100.0 * dis / n if n else None,
        "disagreement_ci95_pct": [None if lo is None else 100.0 * lo, None if hi is None else 100.0 * hi],
        "kin_pass_phys_pass": int(np.sum(kin & phys)), "kin_pass_phys_fail": int(np.sum(kin & ~phys)),
        "kin_fail_phys_pass": int(np.sum(~kin & phys)), "kin_fail_phys_fail": int(np.sum(~kin & ~phys)),
        "physics_pass_pct": 100.0 * float(phys.mean()) if n else None,
    }


def _balanced_disagreement(pred, phys, ctrl, mask) -> float:
    """Mean over controllers of the disagreement on ``mask`` (each controller weighs the same)."""
    rates = [np.mean(pred[mask & (ctrl == c)] != phys[mask & (ctrl == c)]) for c in np.unique(ctrl[mask])]
    return float(np.mean(rates)) if rates else float("nan")


#: Threshold grid of :func:`fit` (m, cosine, m, m).
FIT_GRID = {
    "max_penetration": (0.004, 0.006, 0.008, 0.01, 0.012),
    "min_alignment": (0.3, 0.5, 0.6, 0.7, 0.8, 0.9),
    "min_patch": (0.0, 0.002, 0.003, 0.004, 0.006),
    "slack": (0.0, 0.001, 0.002, 0.003, 0.004),
}


def fit(cs: ClosureSet, feat: dict[str, np.ndarray] | None = None, train: np.ndarray | None = None,
        grid: dict[str, tuple] | None = None):
    """Thresholds of the contact rule with the least disagreement on the training half, every controller
    weighing the same.  Returns ``(ContactThresholds, training disagreement)``; ties keep the first found."""
    import itertools

    from karl.task.grasp_event import ContactThresholds

    feat = feat if feat is not None else contact_features(cs)
    train = split_by_episode(cs) if train is None else train
    grid = grid or FIT_GRID
    phys, ctrl = np.asarray(cs.phys_ok, bool), np.asarray(cs.controller)
    best = None
    for vals in itertools.product(*grid.values()):
        th = ContactThresholds(**dict(zip(grid, vals)))
        s = _balanced_disagreement(contact_verdicts(feat, th), phys, ctrl, train)
        if best is None or s < best[1] - 1e-12:
            best = (th, s)
    return best


def evaluate(cs: ClosureSet, rules: dict[str, np.ndarray], mask: np.ndarray | None = None) -> dict[str, Any]:
    """Per controller and pooled confusion of each rule's verdicts (``rules``: name → (C,) bool) with the
    physics verdicts, on the closures ``mask`` (all when None)."""
    phys, ctrl = np.asarray(cs.phys_ok, bool), np.asarray(cs.controller)
    mask = np.ones(len(cs), bool) if mask is None else mask
    out: dict[str, Any] = {}
    for name, pred in rules.items():
        per = {str(c): confusion(pred[mask & (ctrl == c)], phys[mask & (ctrl == c)])
               for c in np.unique(ctrl[mask])}
        out[name] = {"pooled": confusion(pred[mask], phys[mask]), "per_controller": per,
                     "balanced_disagreement_pct": 100.0 * _balanced_disagreement(pred, phys, ctrl, mask)}
    return out


def calibrate(cs: ClosureSet, *, refit: bool = True) -> dict[str, Any]:
    """Fit the contact rule on the training half (optional) and compare on the held-out half: the
    ``keypoints`` rule (before), the contact rule with the shipped thresholds (``env.toml``), the env's
    own online verdicts (the same rule, evaluated inside the episodes) and the refitted thresholds."""
    from karl.task.config import load_env_config
    from karl.task.grasp_event import ContactThresholds

    cfg = load_env_config()
    train = split_by_episode(cs)
    feat = contact_features(cs)
    shipped = ContactThresholds.of(cfg)
    rules = {
        "keypoints (before)": keypoint_verdicts(cs, cfg.close_distance, cfg.close_max_rel_speed),
        "contact (env.toml)": contact_verdicts(feat, shipped),
        "env online verdict": np.asarray(cs.kin_env, bool),
    }
    out: dict[str, Any] = {"shipped_thresholds": dataclasses.asdict(shipped)}
    if refit:
        th, s = fit(cs, feat, train)
        rules["contact (refit)"] = contact_verdicts(feat, th)
        out["refit_thresholds"] = dataclasses.asdict(th)
        out["refit_train_balanced_disagreement_pct"] = 100.0 * s
    out["held_out"] = evaluate(cs, rules, ~train)
    out["all"] = evaluate(cs, rules)
    a = cs.arrays()
    out["data"] = {
        "closures": len(cs), "unfinished_closures": cs.unfinished,
        "closures_per_controller": dict(Counter(cs.controller)),
        "closures_per_object": dict(Counter(cs.object)),
        "physics_reasons": dict(Counter(cs.reason).most_common()),
        "train_closures": int(train.sum()), "held_out_closures": int((~train).sum()),
        "object_width_at_grasp_m_p10_p50_p90": np.nanpercentile(a["width"], [10, 50, 90]).round(4).tolist()
        if len(cs) else None,
    }
    if any(v >= 0 for v in cs.shadow):
        k = np.asarray(cs.shadow) >= 0
        out["physics_repeatability"] = confusion(np.asarray(cs.shadow)[k] == 1, np.asarray(cs.phys_ok)[k])
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m karl.bench.judge_calibration",
                                 description="Kinematic vs physics judge: collect closures, fit, report.")
    ap.add_argument("--episodes", type=int, default=64, help="episodes per controller and object")
    ap.add_argument("--controllers", default=",".join(CONTROLLERS))
    ap.add_argument("--objects", default=",".join(DEFAULT_OBJECTS), help="';'-separated object names")
    ap.add_argument("--seed", type=int, default=1,
                    help="episode key (the shipped thresholds were fitted on seed 0)")
    ap.add_argument("--n-envs", type=int, default=32)
    ap.add_argument("--data-dir", default="judge_calibration_data",
                    help="one <controller>.npz per controller; an existing file is reused, not re-collected")
    ap.add_argument("--collect-only", action="store_true", help="collect the missing data sets and stop")
    ap.add_argument("--no-refit", action="store_true", help="evaluate the shipped thresholds only")
    ap.add_argument("--shadow-sigma", type=float, default=0.0,
                    help="m: also run each closure's physics with the object shifted by N(0, σ²) per axis")
    ap.add_argument("--json", default=None, help="write the report here (else stdout)")
    args = ap.parse_args(argv)
    from pathlib import Path

    folder = Path(args.data_dir)
    folder.mkdir(parents=True, exist_ok=True)
    objects = [o.strip() for o in args.objects.replace(";", ",").split(",") if o.strip()]
    cs = ClosureSet()
    for c in [c.strip() for c in args.controllers.split(",") if c.strip()]:
        path = folder / f"{c}.npz"
        if not path.exists():
            t = time.perf_counter()
            part = build_dataset([c], objects, args.episodes, seed=args.seed, n_envs=args.n_envs,
                                 shadow_sigma=args.shadow_sigma, on_progress=lambda s: print(s, flush=True))
            part.save(path)
            print(f"{c}: {len(part)} closures in {time.perf_counter() - t:.0f} s -> {path}", flush=True)
        cs.extend(ClosureSet.load(path))
    if args.collect_only:
        return 0
    rep = calibrate(cs, refit=not args.no_refit)
    rep["conditions"] = {
        "episodes_per_controller_and_object": args.episodes, "controllers": args.controllers,
        "objects": objects, "seed": args.seed, "n_envs": args.n_envs,
        "env": "curriculum karl stage 5 (W_KARL, 20 Hz, random start, "
        "blackouts 0.3, tracking failure 3 s), physics judge", "motions": DEFAULT_MOTIONS,
        "split": "held out = odd episode numbers",
    }
    text = json.dumps(rep, indent=1, default=float)
    if args.json:
        Path(args.json).write_text(text)
        for part, label in (("all", "all closures"), ("held_out", "odd episodes")):
            for name, r in rep[part].items():
                print(f"{name:22s} {label:12s} disagreement {r['pooled']['disagreement_pct']:5.1f} % pooled, "
                      f"{r['balanced_disagreement_pct']:5.1f} % per-controller mean | " + "  ".join(
                          f"{c} {v['disagreement_pct']:.1f}" for c, v in r["per_controller"].items()))
    else:
        print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
