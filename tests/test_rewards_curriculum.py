"""Reward terms, the weighted table and curriculum config validation."""

from pathlib import Path

import numpy as np
import pytest

from karl.config import from_dict
from karl.control.curriculum import load_curriculum
from karl.task.rewards import TERM_NAMES, TERMS, RewardInputs, RewardParams, RewardTable, RewardWeights
from karl.errors import ConfigError, UnknownNameError


def _inputs(**kw):
    n = 3
    base = dict(
        dist=np.array([0.1, 0.5, 0.02]), dist_prev=np.array([0.2, 0.4, 0.02]),
        rot_err=np.array([0.1, 1.0, 0.0]), rot_err_prev=np.array([0.2, 1.0, 0.0]),
        collision=np.array([False, True, False]), visible=np.array([True, False, True]),
        closed=np.array([False, True, True]), close_ok=np.array([False, False, True]),
        grasp_success=np.array([False, False, True]), qvel=np.zeros((n, 6)),
    )
    base.update(kw)
    return RewardInputs(**base)


def test_eight_named_terms():
    assert TERM_NAMES == ("grasp", "dist", "dist_over", "align", "collision", "view", "gripper_penalty", "move")
    assert set(TERMS) == set(TERM_NAMES)


def test_term_signs_and_values():
    x, p = _inputs(), RewardParams()
    assert np.array_equal(TERMS["grasp"](x, p), [0, 0, 1])
    d = TERMS["dist"](x, p)
    assert d[0] > 0 and d[1] < 0 and d[2] == 0  # approaching rewarded, receding penalised
    assert d[0] == pytest.approx(np.tanh(1.0) - np.tanh(0.5))
    assert np.array_equal(TERMS["dist_over"](x, p), [0, -1, 0])
    assert TERMS["align"](x, p)[0] > 0
    assert np.array_equal(TERMS["collision"](x, p), [0, -1, 0])
    assert np.array_equal(TERMS["view"](x, p), [0, -1, 0])
    assert np.array_equal(TERMS["gripper_penalty"](x, p), [0, -1, 0])
    x2 = _inputs(qvel=np.full((3, 6), 0.5))
    assert np.allclose(TERMS["move"](x2, p), [-0.25, 0.0, -0.25])  # only near the grasp


def test_hovering_earns_nothing_from_progress_terms():
    x = _inputs(dist_prev=np.array([0.1, 0.5, 0.02]), rot_err_prev=np.array([0.1, 1.0, 0.0]))
    p = RewardParams()
    assert np.allclose(TERMS["dist"](x, p), 0) and np.allclose(TERMS["align"](x, p), 0)


def test_table_sums_weighted_terms_and_reports_each():
    w = RewardWeights(grasp=10, dist=2, dist_over=0, align=0, collision=5, view=1, gripper_penalty=1, move=0)
    total, parts = RewardTable(w)(_inputs())
    assert set(parts) == set(TERM_NAMES)
    assert np.allclose(total, sum(parts.values()))
    assert parts["grasp"][2] == 10 and parts["collision"][1] == -5 and np.all(parts["align"] == 0)


def test_weights_need_every_term():
    with pytest.raises(ConfigError, match="missing key 'move'"):
        from_dict(RewardWeights, {k: 1.0 for k in TERM_NAMES if k != "move"})
    with pytest.raises(ConfigError, match="unknown key"):
        from_dict(RewardWeights, {**{k: 1.0 for k in TERM_NAMES}, "speed": 1.0})


def test_curricula_have_six_and_three_stages_with_karl_rules():
    karl, earl = load_curriculum("karl"), load_curriculum("earl")
    assert len(karl.stages) == 6 and len(earl.stages) == 3
    envs = [s.env_config() for s in karl.stages]
    # SE(2) motion until stage 3, view loss resets from stage 1, 20 Hz from stage 4
    for i, e in enumerate(envs):
        planar = all(m.endswith("_se2") for m in e.motions)
        assert planar == (i < 3)
    assert envs[0].tracking_failure_after < 0 and all(e.tracking_failure_after >= 0 for e in envs[1:])
    assert envs[0].object_start == "near"
    assert [e.control_hz for e in envs] == [10, 10, 10, 10, 20, 20]
    earl_envs = [s.env_config() for s in earl.stages]
    # EARL: last seen pose, no re-registration, no premature-grasp guard (KARL §III-B)
    assert all(e.lost_pose_source == "last" and e.reacquire == "none" and not e.grasp_guard for e in earl_envs)
    assert all(e.reacquire == "reregister" and e.grasp_guard for e in envs)
    with pytest.raises(UnknownNameError):
        load_curriculum("gap-rl")


def test_curriculum_with_bad_stage_override_fails_at_load(tmp_path: Path):
    src = (Path(__file__).resolve().parents[1] / "karl/config/curriculum_earl.toml").read_text()
    bad = tmp_path / "c.toml"
    bad.write_text(src.replace('workspace = "W_EARL"', 'workspace = "W_Q"', 1))
    with pytest.raises(UnknownNameError, match="W_Q"):
        load_curriculum(path=bad)


def test_ablation_variants_change_only_what_is_lost_with_the_ekf_and_keep_the_budgets(tmp_path: Path):
    karl, no_ekf = load_curriculum("karl"), load_curriculum("karl_no_ekf")
    earl, earl_ekf = load_curriculum("earl"), load_curriculum("earl_ekf")
    assert no_ekf.ppo == karl.ppo and len(no_ekf.stages) == 6 and len(earl_ekf.stages) == 3
    # No EKF: last seen pose, cold re-registration only, no guard, no recovery view (it is placed by the EKF's
    # uncertainty); Old Cur.: EKF, seeded re-registration, guard, recovery view
    changed = {"karl_no_ekf": dict(lost_pose_source="last", max_seeded_attempts=0, grasp_guard=False,
                                   lost_target="grasp"),
               "earl_ekf": dict(lost_pose_source="ekf", reacquire="reregister", grasp_guard=True, lost_target="view")}
    for a, b in ((karl, no_ekf), (earl, earl_ekf)):
        for sa, sb in zip(a.stages, b.stages):
            ea, eb = sa.env_config(), sb.env_config()
            assert all(getattr(eb, k) == v for k, v in changed[b.name].items())
            assert eb.replace(**{k: getattr(ea, k) for k in changed[b.name]}) == ea  # nothing else differs
            assert sb.reward == sa.reward and sb.promote_success == sa.promote_success
    # every method has the same total budget (20 M env steps at most, plus the last stage's 1.5 M of tails),
    # and every one ends with the same tails: 1 M kinematic steps, then 0.5 M judged in physics
    assert {sum(s.total_steps for s in c.stages) for c in (karl, no_ekf, earl, earl_ekf)} == {21_500_000}
    for c in (karl, no_ekf, earl, earl_ekf):
        assert [(t.steps, t.reward) for t in c.stages[-1].tails] == [(1_000_000, {"collision": 60.0})] + [
            (500_000, {"collision": 60.0})]
        assert [c.stages[-1].tail_stage(k).env_config().judge for k in (1, 2)] == ["kinematic", "physics"]
    bad = tmp_path / "v.toml"
    bad.write_text('version = 1\nbase = "karl"\nsteps = { "9" = 10 }\n')
    with pytest.raises(ConfigError, match="does not have"):
        load_curriculum(path=bad)


def test_stage_promotion_needs_the_full_window_the_rate_and_the_minimum_steps():
    """StageCallback's rule: stop (promoted) once ``window`` episodes are in, their success rate reaches
    ``promote_success`` and ``min_steps`` are done; stop (not promoted) at the budget; otherwise go on."""
    import dataclasses

    from karl.control.train import StageCallback

    stage = dataclasses.replace(load_curriculum("karl").stage(0), window=10, promote_success=0.8, min_steps=1000)
    cb = StageCallback(stage, budget=5000, save=lambda checkpoint: None, checkpoint_every=10**9, on_progress=None)

    def episodes(*successes: bool, at: int) -> bool:
        cb.num_timesteps = at
        cb.locals = {"infos": [{"outcome": "success" if ok else "collision", "is_success": ok, "episode": {"l": 40},
                                "reward_terms": dict.fromkeys(TERM_NAMES, 0.0)} for ok in successes]}
        return cb._on_step()

    assert episodes(*[True] * 9, at=1200)  # 9 of 10 episodes in the window: not yet
    assert episodes(at=1300)  # a step without finished episodes changes nothing
    assert not episodes(False, at=1400) and cb.promoted  # window full: 9/10 ≥ 0.8 after min_steps
    assert cb.success_rate == pytest.approx(0.9)

    cb = StageCallback(stage, budget=5000, save=lambda checkpoint: None, checkpoint_every=10**9, on_progress=None)
    assert episodes(*[True] * 10, at=500)  # rate 1.0, but before min_steps
    assert episodes(*[False] * 3, at=1100)  # after min_steps the rolling rate is 7/10 < 0.8
    assert cb.success_rate == pytest.approx(0.7) and not cb.promoted
    assert episodes(*[True] * 7, at=1150) and cb.success_rate == pytest.approx(0.7)  # the failures still in
    assert not episodes(True, at=1200) and cb.promoted  # one failure rolled out: 8/10, the bound is inclusive

    cb = StageCallback(stage, budget=5000, save=lambda checkpoint: None, checkpoint_every=10**9, on_progress=None)
    assert episodes(*[False] * 20, at=4000)
    assert not episodes(False, at=5000) and not cb.promoted  # the budget is spent: stop, not promoted
    assert cb.counts == {"collision": 21} and cb.episodes == 21
