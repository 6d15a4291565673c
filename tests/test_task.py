"""The real task: arm limits, the grasp as an event, per-episode seeding, losses and recovery."""

import numpy as np
import pytest

from karl.control.pbvs import PBVSController
from karl.errors import ConfigError, UnknownNameError
from karl.eval.episodes import run_episodes
from karl.task.config import load_env_config
from karl.task.env import BatchedEnv
from karl.task.grasp_event import PHASE_CLOSING, PHASE_OPEN, PHASE_REOPENING
from karl.task.observation import obs_dim
from karl.task.outcomes import OUTCOME_COLLISION, OUTCOME_SUCCESS, OUTCOME_TIMEOUT, OUTCOME_TRACKING


def _pbvs(sim, obs):
    return PBVSController().act(sim)


def test_random_actions_never_break_the_cell_safe_limits():
    cfg = load_env_config().replace(terminate_on_collision=False, episode_time=6.0)
    sim = BatchedEnv(32, cfg, seed=5)
    rng = np.random.default_rng(0)
    qvel_prev = sim.qvel.copy()
    for _ in range(cfg.max_steps):
        sim.step(rng.uniform(-1, 1, (32, 7)) * np.array([1, 1, 1, 1, 1, 1, 0]))
        assert np.abs(sim.qvel).max() <= 1.05 + 1e-9
        assert np.abs(sim.qvel - qvel_prev).max() <= 1.4 * cfg.dt + 1e-9
        qvel_prev = sim.qvel.copy()
    # TCP speed measured from the positions the env integrated: within 2 % of 0.25 m/s
    assert 0.15 < sim.peak_tcp_speed.max() <= 0.25 * 1.02


def test_rated_profile_moves_faster_than_cell_safe():
    peaks = {}
    for profile in ("cell_safe", "ur5e_rated"):
        cfg = load_env_config().replace(limit_profile=profile, terminate_on_collision=False, episode_time=3.0)
        sim = BatchedEnv(16, cfg, seed=1)
        a = np.zeros((16, 7))
        a[:, 0] = 1.0  # base joint at full command: the whole arm swings
        for _ in range(cfg.max_steps):
            sim.step(a)
        peaks[profile] = sim.peak_tcp_speed.max()
    assert peaks["cell_safe"] <= 0.255 and peaks["ur5e_rated"] > 0.5


def test_unknown_limit_profile_is_one_line_error():
    from karl.errors import UnknownNameError

    with pytest.raises(UnknownNameError, match="cell_safe"):
        load_env_config().replace(limit_profile="turbo")


def test_observation_layouts():
    for layout, dim in ((1, 49), (2, 51)):
        sim = BatchedEnv(2, load_env_config().replace(obs_layout=layout), seed=0)
        assert sim._obs.shape == (2, dim) == (2, obs_dim(layout))
    sim = BatchedEnv(2, load_env_config(), seed=0)
    assert np.all(sim._obs[:, 49] <= 1.0) and np.all(sim._obs[:, 50] == 0.0)  # fresh pose: τ = 0


def test_closure_takes_the_closing_time_and_pbvs_grasps_with_the_kinematic_judge():
    cfg = load_env_config().replace(object_start="near", motions={"linear": 1.0}, episode_time=20.0,
                                    tracking_failure_after=3.0)
    res = run_episodes(_pbvs, cfg, 16, n_envs=16, seed=3)
    ok = res.outcome_codes == OUTCOME_SUCCESS
    assert ok.mean() >= 0.5
    sim = BatchedEnv(1, cfg, seed=0)
    # a grasp lasts at least closing + settle + lift + hold (≈ 0.57 + 0.2 + 0.6 + 1.0 s)
    assert np.all(res.times_to_grasp[ok] >= sim.closing_time + sim.lift_time)
    assert sim.closing_time == pytest.approx(0.085 / 0.15)


def test_a_closure_far_from_the_object_fails_and_reopens():
    cfg = load_env_config().replace(motions={"static": 1.0}, terminate_on_collision=False)
    sim = BatchedEnv(4, cfg, seed=0)
    a = np.zeros((4, 7))
    a[:, 6] = 1.0
    sim.step(a)
    assert np.all(sim.phase == PHASE_CLOSING) and sim.closed.all()
    n_close = int(np.ceil(sim.closing_time / cfg.dt))
    a[:, 6] = -1.0
    for _ in range(n_close):
        sim.step(a)
    assert np.all(sim.phase == PHASE_REOPENING) and np.all(sim.attempts == 1) and not sim.success.any()
    for _ in range(n_close):
        sim.step(a)
    assert np.all(sim.phase == PHASE_OPEN) and not sim.closed.any()


def test_collision_on_the_success_step_outranks_it():
    cfg = load_env_config().replace(object_start="near", motions={"static": 1.0}, tracking_failure_after=3.0)
    sim = BatchedEnv(8, cfg, seed=2)
    for _ in range(cfg.max_steps):
        a = PBVSController().act(sim)
        r = sim.step(a)
        held = sim.success & r.terminated
        if held.any():
            break
    # force a collision on the step that succeeds
    held_now = r.terminated & (sim.outcome == OUTCOME_SUCCESS)
    assert held_now.any()
    sim.collision[:] = True
    term, _ = sim._terminate(held_now, 1.0)
    assert np.all(sim.outcome[held_now] == OUTCOME_COLLISION)


def test_episode_k_is_the_same_whatever_the_batch_and_the_control_rate():
    base = load_env_config().replace(motions={"random": 0.5, "disruptive": 0.5}, blackout_prob=0.5)
    a = BatchedEnv(3, base, seed=11)
    b = BatchedEnv(7, base.replace(control_hz=20.0), seed=11)
    # episode 2 sits in slot 2 of both: same start pose, object start and blackout schedule
    assert np.allclose(a.q[2], b.q[2])
    assert np.allclose(a.motion.p_world_obj[2], b.motion.p_world_obj[2])
    assert np.allclose(a.blackout[2], b.blackout[2])
    # reset slot 0 of b: it gets episode 7, a's slot 0 reset 4 times gets episodes 3..6 then 7
    b.reset(np.array([0]))
    for _ in range(5):
        a.reset(np.array([0]))
    assert a.episode_index[0] == b.episode_index[0] == 7
    assert np.allclose(a.q[0], b.q[0]) and np.allclose(a.motion.p_world_obj[0], b.motion.p_world_obj[0])
    c = BatchedEnv(3, base, seed=12)
    assert not np.allclose(a.motion.p_world_obj[2], c.motion.p_world_obj[2])


def _long_blackout(cfg):
    return cfg.replace(motions={"static": 1.0}, blackout_prob=1.0, blackout_start=[0.5, 0.5],
                       blackout_time=[1.5, 1.5], tracking_failure_after=3.0, terminate_on_collision=False,
                       episode_time=8.0)


def _hold_still(cfg, n: int = 8):
    """Run ``n`` envs with the arm still and the gripper open; the env and each env's first outcome."""
    sim = BatchedEnv(n, cfg, seed=0)
    a = np.zeros((n, 7))
    a[:, 6] = -1
    outcomes = np.zeros(n, int)
    for _ in range(cfg.max_steps):
        r = sim.step(a)
        outcomes = np.where((outcomes == 0) & (r.terminated | r.truncated), sim.outcome, outcomes)
    return sim, outcomes


def test_earl_never_recovers_a_long_loss_and_fails_tracking():
    cfg = _long_blackout(load_env_config()).replace(reacquire="none", lost_pose_source="last", grasp_guard=False)
    sim, outcomes = _hold_still(cfg)
    # the mask returns after 2 s (the camera still looks at the static object) but the pose never does
    assert np.all(outcomes == OUTCOME_TRACKING)


def test_karl_re_registers_after_a_long_loss():
    sim, outcomes = _hold_still(_long_blackout(load_env_config()))
    assert np.all(sim.reacq.attempts >= 1)
    # a static object and an EKF mean on it: the seeded registration recovers it in time in most episodes
    assert np.mean(outcomes == OUTCOME_TIMEOUT) >= 0.75
    assert np.mean(sim.reacq.recoveries >= 1) >= 0.75


def test_short_gaps_are_bridged_by_the_tracker_without_registration():
    sim, outcomes = _hold_still(_long_blackout(load_env_config()).replace(blackout_time=[0.2, 0.2], reacquire="none"), 4)
    assert np.all(outcomes == OUTCOME_TIMEOUT) and np.all(sim.reacq.attempts == 0)


@pytest.mark.slow
def test_physics_judge_accepts_pbvs_grasps_inside_the_episode():
    cfg = load_env_config().replace(object_start="near", motions={"linear": 1.0}, episode_time=20.0,
                                    tracking_failure_after=3.0, judge="physics")
    res = run_episodes(_pbvs, cfg, 8, n_envs=8, seed=3)
    ok = res.outcome_codes == OUTCOME_SUCCESS
    assert ok.mean() >= 0.5
    assert np.all(res.times_to_grasp[ok] >= 0.085 / 0.15 + 0.2 + 0.4 + 1.0 - 0.1)


def test_recovery_view_backs_the_target_off_while_lost():
    cfg = _long_blackout(load_env_config()).replace(episode_time=1.5)
    grasp, view = BatchedEnv(4, cfg, seed=0), BatchedEnv(4, cfg.replace(lost_target="view"), seed=0)
    a = np.zeros((4, 7))
    a[:, 6] = -1
    for _ in range(cfg.max_steps - 1):
        grasp.step(a)
        view.step(a)
    assert not view.has_pose.any() and np.all(view.lost_time > cfg.tracker_bridge_s)
    # same state, but the observed target lies ≥ 8 cm further back along the approach axis
    assert np.allclose(grasp.q, view.q)
    back = np.linalg.norm((view.P_o - grasp.P_o).reshape(4, -1, 3), axis=2).mean(axis=1)
    assert np.all(back >= 0.08 - 1e-6) and np.all(back <= 0.25 + 1e-6)


def test_a_batch_over_an_object_set_steps_every_object():
    from karl.objects.sets import resolve_objects
    from karl.task.vec_env import KarlVecEnv

    env = KarlVecEnv(13, load_env_config().replace(object="builtin", episode_time=1.0), seed=0)
    names = resolve_objects("builtin")
    assert env.sim.names == names and len(env.sim.groups) == 6
    assert sorted({g.obj.name for g in env.sim.groups}) == sorted(names)
    obs = env.reset()
    assert obs.shape == (13, 51)
    a = np.zeros((13, 7), np.float32)
    for _ in range(10):
        obs, r, done, infos = env.step(a)
    assert done.all() and all(i["outcome"] == "timeout" for i in infos)  # 1 s limit, gripper never closed
    assert obs.shape == (13, 51) and np.isfinite(obs).all()
    # each object keys its episodes with its own row: no two objects share an episode stream
    assert len({int(env.sim.keys[g.rows.start]) for g in env.sim.groups}) == 6


def _judge_closure(drift, rule="contact", dt=0.05):
    """One closure of the kinematic judge on the cylinder's side grasp: the TCP starts on the grasp and
    moves by ``drift(t)`` (m, grasp frame) at ``t`` s into the closing; returns the verdict."""
    from karl.objects.spec import primitive_object
    from karl.task.grasp_event import KinematicJudge

    obj = primitive_object("cylinder")
    cfg = load_env_config().replace(close_rule=rule)
    G = obj.T_obj_grasp[4]  # approach along −x of the object, at mid-height
    judge = KinematicJudge(1, cfg.close_distance, cfg.close_max_rel_speed)
    judge.begin(np.array([0]))
    T_obj = np.eye(4)[None]
    n = int(np.ceil(0.085 / 0.15 / dt - 1e-9)) + 1
    p_prev = G[:3, 3].copy()
    for k in range(n):
        t = k * dt
        T_tcp = G.copy()
        T_tcp[:3, 3] = G[:3, 3] + G[:3, :3] @ np.asarray(drift(t), float)
        err = np.array([np.linalg.norm(T_tcp[:3, 3] - G[:3, 3])])
        speed = np.array([np.linalg.norm(T_tcp[:3, 3] - p_prev) / dt])
        p_prev = T_tcp[:3, 3]
        judge.observe(np.array([True]), err, speed, T_world_tcp=T_tcp[None], T_world_obj=T_obj,
                      phase_t=np.array([t]), dt=dt, obj=obj, cfg=cfg)
    return bool(judge.ok[0])


def test_kinematic_judge_passes_a_still_aligned_closure_and_fails_one_drifting_6cm_off():
    still = lambda t: (0.0, 0.0, 0.0)  # noqa: E731
    # drifting 6 cm off the grasp along the closing axis within the first 0.2 s: only one pad meets the object
    off = lambda t: (min(t / 0.2, 1.0) * 0.06, 0.0, 0.0)  # noqa: E731
    for rule in ("contact", "keypoints"):
        assert _judge_closure(still, rule), rule
        assert not _judge_closure(off, rule), rule
    # backed 6 cm out along the approach from the start: the pads close in front of the object
    assert not _judge_closure(lambda t: (0.0, 0.0, -0.06))
    # a policy that moves on once the pads have closed on the object (10 cm/s after 0.3 s): physics carries
    # the object in the hand; the contact rule passes it, the keypoint rule did not
    late = lambda t: (0.1 * max(t - 0.3, 0.0), 0.0, 0.0)  # noqa: E731
    assert _judge_closure(late, "contact") and not _judge_closure(late, "keypoints")


def test_close_rule_and_thresholds_are_validated():
    from karl.errors import ConfigError, UnknownNameError

    with pytest.raises(UnknownNameError):
        load_env_config().replace(close_rule="nearby")
    with pytest.raises(ConfigError):
        load_env_config().replace(close_min_alignment=1.5)
    with pytest.raises(ConfigError):
        load_env_config().replace(close_max_penetration=-0.001)


def test_a_failed_closure_reopens_and_a_retry_on_the_grasp_succeeds():
    """Close at once (far from the object): the closure fails and reopens; PBVS then drives to the grasp
    and closes again, and that retry ends the episode as a success (two closures, one failed attempt)."""
    cfg = load_env_config().replace(object_start="near", motions={"static": 1.0}, episode_time=25.0,
                                    tracking_failure_after=3.0)
    sim = BatchedEnv(4, cfg, seed=2)
    a = np.zeros((4, 7))
    a[:, 6] = 1.0
    sim.step(a)
    assert np.all(sim.phase == PHASE_CLOSING)
    done = np.zeros(4, bool)
    outcome = np.zeros(4, int)
    for _ in range(cfg.max_steps - 1):
        r = sim.step(PBVSController().act(sim))
        new = (r.terminated | r.truncated) & ~done
        outcome[new] = sim.outcome[new]
        done |= new
        if done.all():
            break
    ok = outcome == OUTCOME_SUCCESS
    assert ok.mean() >= 0.5, outcome
    assert np.all(sim.attempts[ok] >= 1) and np.all(sim.closures[ok] >= 2)  # the failure, then the retry


def test_a_grasp_event_in_progress_pauses_the_tracking_failure_clock():
    """The arm swings away from a static object; envs 2 and 3 keep commanding a closure.  The tracking-failure
    clock counts only steps begun with the gripper open or reopening (the object in a closing hand is
    told by the fingers, not the camera), so the closing envs end as tracking failures later than the open
    ones, by the time they spent closing."""
    cfg = load_env_config().replace(motions={"static": 1.0}, tracking_failure_after=1.05, grasp_guard=False,
                                    terminate_on_collision=False, episode_time=8.0, object_start="near")
    sim = BatchedEnv(4, cfg, seed=0)
    a = np.zeros((4, 7))
    a[:, 0], a[:, 6] = 1.0, -1.0  # base joint at full speed, gripper open
    a[2:, 6] = 1.0  # ... or closing, over and over (every closure far from the object fails and reopens)
    t_end, first_blind, closing_s = np.full(4, np.nan), np.full(4, np.nan), np.zeros(4)
    for k in range(cfg.max_steps):
        before, clock = sim.phase.copy(), sim.lost_search_time.copy()
        r = sim.step(a)
        running = np.isnan(t_end)
        searching = (before == PHASE_OPEN) | (before == PHASE_REOPENING)
        blind = ~sim.has_pose & running & ~r.terminated
        np.testing.assert_allclose(sim.lost_search_time[blind], clock[blind] + cfg.dt * searching[blind])
        closing_s += cfg.dt * ((before == PHASE_CLOSING) & ~sim.has_pose & running)
        first_blind = np.where(np.isnan(first_blind) & ~sim.has_pose, (k + 1) * cfg.dt, first_blind)
        ends = r.terminated & running
        assert np.all(sim.outcome[ends] == OUTCOME_TRACKING)
        t_end[ends] = (k + 1) * cfg.dt
        if not np.isnan(t_end).any():
            break
    assert np.all(closing_s[2:] >= 0.4) and np.all(closing_s[:2] == 0)
    # blind time to the end = the limit (on the step grid) + the time paused while closing
    np.testing.assert_allclose(t_end - first_blind + cfg.dt, np.ceil(1.05 / cfg.dt) * cfg.dt + closing_s, atol=1e-9)


def test_losing_the_view_ends_the_episode_as_a_tracking_failure_after_the_limit():
    """The arm swings away from a static object: the object leaves the view and, with no pose for more
    than ``tracking_failure_after`` s, the episode terminates (not truncates) as a tracking failure.  (Limits
    off the 0.1 s grid: the lost time is a sum of steps, so a limit on the grid could end one step early.)"""
    for after in (1.05, 2.05):
        cfg = load_env_config().replace(motions={"static": 1.0}, tracking_failure_after=after,
                                        terminate_on_collision=False, episode_time=8.0, object_start="near")
        sim = BatchedEnv(4, cfg, seed=0)
        a = np.zeros((4, 7))
        a[:, 0], a[:, 6] = 1.0, -1.0  # base joint at full speed, gripper open
        first_lost, t_end = np.full(4, np.nan), np.full(4, np.nan)
        for k in range(cfg.max_steps):
            r = sim.step(a)
            t = (k + 1) * cfg.dt
            first_lost = np.where(np.isnan(first_lost) & ~sim.visible, t, first_lost)
            assert not r.truncated.any()
            ends = r.terminated & np.isnan(t_end)
            assert np.all(sim.outcome[ends] == OUTCOME_TRACKING)
            t_end[ends] = t
            if not np.isnan(t_end).any():
                break
        # the first blind step counts one dt of lost time; the episode ends once it exceeds the limit
        np.testing.assert_allclose(t_end - first_lost + cfg.dt, np.ceil(after / cfg.dt) * cfg.dt, atol=1e-9)
    # without the limit the same swing runs to the time limit, blind for most of it
    sim = BatchedEnv(4, cfg.replace(tracking_failure_after=-1.0, episode_time=4.0), seed=0)
    for _ in range(sim.cfg.max_steps):
        r = sim.step(a)
        assert not r.terminated.any()
    assert r.truncated.all() and np.all(sim.outcome == OUTCOME_TIMEOUT) and not sim.visible.any()


def _blackout_run(source: str, n: int = 3):
    cfg = load_env_config().replace(motions={"linear": 1.0}, blackout_prob=1.0, blackout_start=[0.4, 0.8],
                                    blackout_time=[0.6, 1.2], tracking_failure_after=-1.0,
                                    terminate_on_collision=False, episode_time=2.5, object_start="near",
                                    lost_pose_source=source)
    sim = BatchedEnv(n, cfg, seed=4)
    a = np.zeros((n, 7))
    a[:, 6] = -1
    log = []
    for k in range(cfg.max_steps):
        sim.step(a)
        log.append(((k + 1) * cfg.dt, sim.visible.copy(), sim.lost_time.copy(), sim.T_world_obj_est[:, :3, 3].copy(),
                    sim.T_world_obj_true[:, :3, 3].copy(), sim.has_pose.copy()))
    return sim, log


def test_the_blackout_window_and_the_pose_source_while_out_of_view():
    """Inside each env's blackout window [start, end) the mask is gone (and only there); meanwhile the
    observed pose is the EKF's prediction (KARL, moving on with the estimated velocity) or the last seen
    pose (EARL, frozen), on the same episodes."""
    runs = {src: _blackout_run(src) for src in ("ekf", "last")}
    err_end = {}
    for src, (sim, log) in runs.items():
        start, end = sim.blackout[:, 0], sim.blackout[:, 1]
        assert np.all(end - start >= 0.6 - 1e-9) and np.all(end - start <= 1.2 + 1e-9)
        last_seen = None
        for t, vis, lost, est, _, fresh in log:
            inside = (t >= start - 1e-9) & (t < end - 1e-9)
            np.testing.assert_array_equal(vis, ~inside)  # the mask: exactly outside the window
            assert not (fresh & ~vis).any()  # no pose without the mask
            if last_seen is None:
                assert fresh.all()
                last_seen = (np.full(len(start), t), est.copy())
            seen_t = np.where(fresh, t, last_seen[0])
            np.testing.assert_allclose(lost, t - seen_t, atol=1e-9)  # time since the last fresh pose
            if src == "last":
                np.testing.assert_array_equal(est[~fresh], last_seen[1][~fresh])  # frozen at the last sighting
            last_seen = (seen_t, np.where(fresh[:, None], est, last_seen[1]))
        # the estimate's error on the last blind step of each env
        err = []
        for i in range(len(start)):
            t_last = max(x[0] for x in log if not x[5][i])
            _, _, _, est, true, _ = next(x for x in log if x[0] == t_last)
            err.append(np.linalg.norm(est[i] - true[i]))
        err_end[src] = np.array(err)
    np.testing.assert_array_equal(runs["ekf"][1][5][4], runs["last"][1][5][4])  # same episodes
    est_ekf = np.array([x[3] for x in runs["ekf"][1]])
    blind = ~np.array([x[5] for x in runs["ekf"][1]])
    moved = np.linalg.norm(np.diff(est_ekf, axis=0), axis=2)[blind[1:] & blind[:-1]]
    assert np.all(moved > 1e-4)  # the EKF's prediction moves on while blind
    assert np.all(err_end["ekf"] < 0.5 * err_end["last"]), err_end


def test_reward_terms_inside_the_env_follow_the_documented_formulas():
    """Every weighted term the env returns, recomputed here from the env's own state with the formulas of
    karl.task.rewards written out (φ(d) = 1 − tanh(5 d), ψ = φ(d)(1 − tanh(2 θ)), 0.35 m, 0.12 m), and
    their sum is the reward."""
    from karl.task.rewards import DEFAULT_WEIGHTS as W

    cfg = load_env_config().replace(terminate_on_collision=False, episode_time=6.0, object_start="near")
    sim = BatchedEnv(8, cfg, seed=7)
    rng = np.random.default_rng(1)
    phi = lambda d: 1.0 - np.tanh(5.0 * d)  # noqa: E731
    psi = lambda d, th: phi(d) * (1.0 - np.tanh(2.0 * th))  # noqa: E731
    seen = {k: False for k in ("dist_over", "collision", "view", "move", "gripper_penalty")}
    pbvs = PBVSController()
    for k in range(60):
        d0, th0 = sim.dist.copy(), sim.rot_err.copy()
        # random joint speeds first, then PBVS (plus noise) towards the grasp so the near-grasp terms fire
        a = rng.uniform(-1, 1, (8, 7)) if k < 15 else pbvs.act(sim) + rng.normal(0, 0.2, (8, 7))
        a[:, 6] = 1.0 if k == 0 else -1.0  # one closure far from the object, on the first step
        was_closing = sim.phase == PHASE_CLOSING
        r = sim.step(a)
        d, th = sim.dist, sim.rot_err
        failed = was_closing & (sim.phase == PHASE_REOPENING)
        expect = {
            "grasp": np.zeros(8),
            "dist": W.dist * (phi(d) - phi(d0)),
            "dist_over": -W.dist_over * (d > 0.35),
            "align": W.align * (psi(d, th) - psi(d0, th0)),
            "collision": -W.collision * sim.collision,
            "view": -W.view * ~sim.visible,
            "gripper_penalty": -W.gripper_penalty * failed,
            "move": -W.move * (d < 0.12) * np.mean(sim.qvel**2, axis=1),
        }
        for name, v in expect.items():
            np.testing.assert_allclose(r.terms[name], v, atol=1e-9, err_msg=f"{name} at step {k}")
            if name in seen:
                seen[name] |= bool(np.any(v != 0))
        np.testing.assert_allclose(r.reward, sum(r.terms.values()), rtol=1e-6, atol=1e-6)
    assert seen["gripper_penalty"] and seen["move"], seen  # the rarer terms were exercised


@pytest.mark.slow
def test_palm_on_an_object_the_fingers_hold_in_physics_is_no_collision():
    """Physics judge: once the closing fingers hold the object in physics, the env tests collisions with
    the object where physics has it.  The scripted path carrying its phantom into the palm meanwhile is
    no collision (before that fix it ended the episode as one); the grasp then holds and lifts."""
    from karl.geometry import invert
    from karl.sim.kinematics import solve_ik

    cfg = load_env_config().replace(motions={"static": 1.0}, oracle_noise=False, object_start="near",
                                    judge="physics")
    sim = BatchedEnv(1, cfg, seed=0)
    T_goal = sim.T_world_obj_true[0] @ sim.T_obj_target[0]
    q, err = solve_ik(T_goal @ invert(sim.T_tool0_tcp), sim.q[0])
    assert err < 1e-5
    sim.q[0] = q
    a = np.zeros((1, 7))
    sim.step(a)
    a[0, 6] = 1.0
    approach = T_goal[:3, 2]
    pushed = rechecked = 0
    for _ in range(200):
        if sim._phys_released[0] and sim.phase[0] == PHASE_CLOSING:
            sim.motion.p_world_obj[0] = T_goal[:3, 3] - 0.06 * approach  # the script puts its phantom in the palm
            pushed += 1
        r = sim.step(a)
        rechecked += int(sim.phase[0] == PHASE_CLOSING and sim._phys_released[0])
        if r.terminated[0] or r.truncated[0]:
            break
    assert pushed >= 2 and rechecked >= 2
    assert sim.outcome[0] == OUTCOME_SUCCESS and sim.collision_kind[0] == 0
    sim.close()


def test_a_failed_closure_hands_the_object_back_where_physics_left_it():
    """After a failed closure that physics had taken, the scripted motion goes on from the physics position
    (inside the motion's box), keeping the script's orientation; closed-form paths keep their path."""
    cfg = load_env_config().replace(motions={"linear": 1.0}, object_start="near", judge="physics")
    sim = BatchedEnv(2, cfg, seed=0)
    p0 = sim.motion.p_world_obj.copy()
    sim._T_world_obj_phys[:, :3, 3] = p0 + np.array([0.03, -0.02, 0.05])
    sim._hand_back(np.array([0]))
    q0 = sim.motion.q_world_obj.copy()
    np.testing.assert_allclose(sim.motion.p_world_obj[0], p0[0] + [0.03, -0.02, 0.05])
    np.testing.assert_array_equal(sim.motion.q_world_obj, q0)
    np.testing.assert_array_equal(sim.motion.p_world_obj[1], p0[1])  # not handed back
    sim._T_world_obj_phys[0, :2, 3] = [50.0, -50.0]  # far outside: clipped to the motion's box
    sim._hand_back(np.array([0]))
    sim._T_world_obj_phys[0, 2, 3] = -1.0  # below the table: clipped to the box's floor
    sim._hand_back(np.array([0]))
    assert np.all(sim.motion.p_world_obj[0] <= sim.motion.upper_env[0] + 1e-12)
    assert np.all(sim.motion.p_world_obj[0] >= sim.motion.lower_env[0] - 1e-12)
    assert sim.motion.p_world_obj[0, 2] == pytest.approx(sim.motion.lower_env[0, 2])
    sim.close()


def _pad_contacts_reference(model, T, opening, pads):
    """The contact rule's pad test written out over every surface sample (no cells), in numpy."""
    from karl.task.grasp_event import PATCH_DEPTH, _pad_z

    zp = _pad_z(pads, opening)
    reach, align, patch = np.full((len(T), 2), -1.0), np.zeros((len(T), 2)), np.zeros((len(T), 2))
    for e in range(len(T)):
        X = (model.points - T[e, :3, 3]) @ T[e, :3, :3]  # samples in the TCP frame
        nx = model.normals @ T[e, :3, 0]
        sweep = (np.abs(X[:, 1]) <= pads.half_y) & (np.abs(X[:, 2] - zp[e]) <= pads.half_z)
        for side, s in enumerate((1.0, -1.0)):
            sx = s * X[:, 0]
            if (sweep & (sx > 0)).any():
                reach[e, side] = sx[sweep & (sx > 0)].max()
            r = reach[e, side]
            if r <= 0:
                continue
            p = sweep & (sx >= r - PATCH_DEPTH) & (sx > 0)
            align[e, side] = (s * nx[p]).mean()
            patch[e, side] = min(np.ptp(X[p, 1]), np.ptp(X[p, 2]))
    return reach, align, patch


def test_pad_contacts_over_cells_match_every_sample_for_several_objects_in_one_call():
    """The kinematic judge's pad test skips whole cells of samples outside the pad's sweep and serves a
    batch over several objects in one call; it must find exactly what a pass over every sample finds
    (and the fingers' penetration over the set what it finds per object)."""
    from karl.grasping import load_target
    from karl.task.grasp_event import ContactSet, contact_model, finger_penetration, pad_contacts, pad_geometry

    pads = pad_geometry()
    objs = [load_target(n) for n in ("cereal_box", "coffee_cup", "bottle")]
    models = [contact_model(o) for o in objs]
    rng = np.random.default_rng(4)
    m = 300
    which = rng.integers(0, len(objs), m)
    T = np.tile(np.eye(4), (m, 1, 1))
    for e in range(m):  # TCPs around each object's grasps, up to 3 cm and 25° off
        g = objs[which[e]].T_obj_grasp[rng.integers(len(objs[which[e]].T_obj_grasp))]
        w = rng.normal(size=3)
        w *= np.deg2rad(25) * rng.uniform() / np.linalg.norm(w)
        K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        th = np.linalg.norm(w)
        R = np.eye(3) + np.sin(th) / th * K + (1 - np.cos(th)) / th**2 * K @ K
        T[e, :3, :3] = g[:3, :3] @ R
        T[e, :3, 3] = g[:3, 3] + rng.uniform(-0.03, 0.03, 3)
    opening = rng.uniform(pads.min_opening, pads.stroke, m)
    reach, align, patch = pad_contacts(ContactSet.of(models), T, opening, pads, which=which)
    touched = 0
    for k, model in enumerate(models):
        rows = which == k
        ref = _pad_contacts_reference(model, T[rows], opening[rows], pads)
        np.testing.assert_allclose(reach[rows], ref[0], atol=1e-12)  # numpy sums in another order
        np.testing.assert_allclose(align[rows], ref[1], atol=1e-12)
        np.testing.assert_allclose(patch[rows], ref[2], atol=1e-12)
        one = pad_contacts(model, T[rows], opening[rows], pads)  # one model, as karl.robot.sim calls it
        for a, b in zip(one, (reach[rows], align[rows], patch[rows])):
            np.testing.assert_array_equal(a, b)
        touched += int((ref[0] > 0).all(axis=1).sum())
    assert touched > 50  # the poses put both pads on the object often
    # the fingers' penetration, one call over the set = one call per object
    pen = finger_penetration(ContactSet.of(models), T, pads, which=which)
    for k, model in enumerate(models):
        np.testing.assert_array_equal(pen[which == k], finger_penetration(model, T[which == k], pads))
    assert 0.0 < (pen > 0).mean() < 1.0
    # ... and what every face of every part gives (the kernel skips parts by their bounding spheres)
    for e in range(m):
        model = models[which[e]]
        X = pads.finger_samples @ T[e, :3, :3].T + T[e, :3, 3]
        D = model.plane_b[None, :] - X @ model.plane_n.T  # (samples, faces)
        ps = model.part_start
        depth = np.max([D[:, ps[p]: ps[p + 1]].min(axis=1) for p in range(len(ps) - 1)], axis=0)
        assert abs(pen[e] - max(0.0, depth.max())) < 1e-12


def _blackout_starts(cfg, n: int = 12, steps: int = 60, controller=None):
    """Step ``n`` envs (PBVS, or the arm still with the gripper open) and return each env's blackout as
    it stands after ``steps`` steps, the visibility per step (steps, n) and each env's distance to its
    grasp before every step (steps, n), m."""
    sim = BatchedEnv(n, cfg, seed=5)
    vis, dist = [], []
    for _ in range(steps):
        dist.append(sim.dist.copy())
        if controller is None:
            a = np.zeros((n, 7))
            a[:, 6] = -1
        else:
            a = controller.act(sim)
        sim.step(a)
        vis.append(sim.visible.copy())
    return sim, np.array(vis), np.array(dist)


def test_a_forced_blackout_pauses_the_tracking_failure_clock():
    """A forced blackout is the experiment's stimulus, not the method's failure: while it hides a static object
    in view, ``lost_time`` grows but the tracking-failure clock does not, so a 2 s blackout under a 1 s
    failure rule ends in a re-registration (KARL) and in a tracking failure 1 s after the blackout (EARL)."""
    base = load_env_config().replace(motions={"static": 1.0}, tracking_failure_after=1.0, object_start="near",
                                     blackout_prob=1.0, blackout_start=[1.0, 1.0], blackout_time=[2.0, 2.0],
                                     terminate_on_collision=False, episode_time=6.0)
    a = np.zeros((4, 7))
    a[:, 6] = -1.0  # the arm holds still, the gripper open
    for reacquire, end in (("reregister", None), ("none", 4.0)):
        sim = BatchedEnv(4, base.replace(reacquire=reacquire), seed=0)
        t_end = np.full(4, np.nan)
        for k in range(base.max_steps):
            r = sim.step(a)
            t = (k + 1) * base.dt
            if k == 0:
                assert sim.has_pose.all()  # in view before the blackout
            if 1.0 + base.dt < t < 3.0 - 1e-9:
                assert not sim.visible.any() and np.all(sim.lost_search_time == 0.0)
                assert np.all(sim.lost_time > 0.0)
            t_end = np.where(np.isnan(t_end) & r.terminated, t, t_end)
            if not np.isnan(t_end).any():
                break
        if end is None:  # back within the measured re-registration latency, never a tracking failure
            assert np.all(np.isnan(t_end)) and sim.has_pose.all() and np.all(sim.reacq.recoveries >= 1)
        else:  # EARL: no re-registration, so the failure comes 1 s after the blackout ended
            assert np.all(sim.outcome == OUTCOME_TRACKING)
            np.testing.assert_allclose(t_end, end + base.dt, atol=base.dt + 1e-9)


def test_approach_triggered_blackout_falls_in_the_approach():
    """``blackout_trigger = "approach"``: the loss begins at the first step inside ``blackout_start`` at which
    the open gripper is within the episode's trigger distance of its grasp, or at the window's end; it lasts
    the episode's drawn time and hides the mask; the time trigger is unchanged."""
    base = load_env_config().replace(motions={"static": 1.0}, blackout_prob=1.0, blackout_start=[1.0, 2.0],
                                     blackout_time=[0.5, 0.5], terminate_on_collision=False, episode_time=6.0,
                                     blackout_trigger="approach")
    dt = base.dt
    # always near: every blackout begins on the first step at or after 1 s; never near: at 2 s
    for d, start in ((50.0, 1.0), (0.0, 2.0)):
        sim, vis, _ = _blackout_starts(base.replace(blackout_approach=[d, d]))
        np.testing.assert_allclose(sim.blackout[:, 0], start, atol=1e-9)
        np.testing.assert_allclose(sim.blackout[:, 1] - sim.blackout[:, 0], 0.5, atol=1e-9)
        k = int(round(start / dt)) - 1  # step index whose t = start
        assert not vis[k : k + int(round(0.5 / dt))].any()  # blind for the whole blackout
    # PBVS approaching: each blackout begins at the first step inside the window with the gripper within the
    # episode's trigger distance (m) of its grasp, or at the window's end
    cfg = base.replace(blackout_approach=[0.10, 0.25], blackout_start=[0.5, 4.0], episode_time=8.0)
    sim, vis, dist = _blackout_starts(cfg, steps=int(round(4.0 / dt)), controller=PBVSController())
    t0 = sim.blackout[:, 0]
    assert np.all((t0 >= 0.5 - 1e-9) & (t0 <= 4.0 + 1e-9))
    triggered = 0
    for i in range(sim.n):
        k = int(round(t0[i] / dt)) - 1
        ks = np.arange(int(round(0.5 / dt)) - 1, k)
        if t0[i] < 4.0 - 1e-9:
            triggered += 1
            assert dist[k, i] <= sim._blackout_dist[i] + 1e-12  # near on the step it began
        assert np.all(dist[ks, i] > sim._blackout_dist[i])  # and not near on any step before it
    assert triggered >= sim.n // 2  # PBVS gets within 10-25 cm of most grasps within 4 s
    assert np.all((sim._blackout_dist >= 0.10) & (sim._blackout_dist <= 0.25))
    # the time trigger: drawn inside blackout_start at reset, whatever the gripper does
    timed = BatchedEnv(12, cfg.replace(blackout_trigger="time"), seed=5)
    assert np.all((timed.blackout[:, 0] >= 0.5) & (timed.blackout[:, 0] <= 4.0))
    np.testing.assert_allclose(timed.blackout[:, 1] - timed.blackout[:, 0], 0.5)
    assert not timed._blackout_pending.any()
    with pytest.raises(UnknownNameError, match="blackout trigger"):
        base.replace(blackout_trigger="sometimes")


def test_view_backoff_is_validated_and_moves_the_recovery_view():
    """``view_backoff`` is checked at load, and while lost the observation's target follows it."""
    with pytest.raises(ConfigError, match="view_backoff"):
        load_env_config().replace(view_backoff=[0.3, 2.0, 0.2])
    base = load_env_config().replace(motions={"static": 1.0}, object_start="near", lost_target="view",
                                     blackout_prob=1.0, blackout_start=[0.5, 0.5], blackout_time=[2.0, 2.0],
                                     terminate_on_collision=False, episode_time=2.0)
    a = np.zeros((3, 7))
    a[:, 6] = -1.0
    target = {}
    for b in (0.1, 0.3):  # 10 and 30 cm, whatever the uncertainty
        sim = BatchedEnv(3, base.replace(view_backoff=[b, 0.0, b]), seed=0)
        for _ in range(int(round(1.2 / base.dt))):  # 0.7 s into the blackout, past the tracker's bridge
            sim.step(a)
        target[b] = sim.P_o.copy()  # the target's keypoints (world frame, m)
    shift = np.linalg.norm(target[0.3] - target[0.1], axis=-1)
    np.testing.assert_allclose(shift, 0.2, atol=1e-6)  # every target keypoint backed off 20 cm further
