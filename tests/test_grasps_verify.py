"""Physics verification (close, lift, shake) and the shipped grasp pools."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from karl.geometry import make_T
from karl.grasping import load_grasp_pool, load_target, run_trial, verify_grasps
from karl.grasping.gripper_rig import GripperRig
from karl.grasping.verify import VerifyConfig, hold_rate
from karl.objects import find_object, list_objects


@pytest.fixture(scope="module")
def can():
    obj = load_target("soda can")
    pool = load_grasp_pool(find_object("soda can").grasps_file)
    return obj, pool, GripperRig(obj)


def test_nominal_grasp_holds_and_offset_grasp_drops(can):
    obj, pool, rig = can
    T, w = pool.T_obj_grasp[0], float(pool.width[0])
    r = run_trial(rig, T, w, VerifyConfig())
    assert r.held and r.pad_contacts == 2 and r.drift < 0.006  # ≈ 5.4 mm of slip under the shake
    assert abs(r.opening - w) < 0.003  # pads barely sink into the can
    # the same grasp backed off 6 cm along the approach closes on air and the can falls away
    miss = run_trial(rig, T @ make_T(np.array([0.0, 0.0, -0.06]), np.eye(3)), w, VerifyConfig())
    assert not miss.held and miss.opening < 0.006


def test_too_heavy_object_slips(can):
    obj, pool, _ = can
    heavy = dataclasses.replace(
        obj, mass=40.0, parts=tuple(dataclasses.replace(p, mass=None if p.visual_only else 40.0 / 1)
                                    for p in obj.parts),
    )
    rig = GripperRig(heavy)
    res = verify_grasps(rig, pool.T_obj_grasp[:3], pool.width[:3], VerifyConfig(n_perturbed=0))
    assert not res.held.any()


@pytest.mark.slow
def test_top10_hold_rate_under_perturbation(can):
    """Top-10 pool grasps hold in ≥ 90 % of fresh ±5 mm / ±5° trials."""
    obj, pool, rig = can
    rate = hold_rate(rig, obj.T_obj_grasp[:10], pool.width[pool.held][:10], 3, np.random.default_rng(7))
    assert rate.mean() >= 0.9


def test_shipped_pools_meet_the_targets():
    for e in list_objects():
        pool = load_grasp_pool(e.grasps_file)
        assert pool.n_held >= 50, e.name
        assert np.all(pool.held[: pool.n_held]) and not np.any(pool.held[pool.n_held:])
        assert np.all(np.diff(pool.score[: pool.n_held]) <= 1e-12)
        # the stored bookkeeping agrees with itself: a held grasp held at least its nominal trial, a failed
        # one ran only that trial and scores 0 (the build time is measured by `karl bench grasps`, not here)
        assert np.all(pool.trials_held <= pool.trials) and np.all(pool.trials_held[pool.held] >= 1)
        assert np.all(pool.trials[~pool.held] == 1) and np.all(pool.score[~pool.held] == 0)
        # 200 candidates were asked for; a slim procedural shape may yield fewer collision-free ones
        assert 100 <= len(pool) <= 200, e.name
        assert len(pool) == 200 or e.meta.generator, e.name


@pytest.mark.parametrize("name", ["soda can", "cereal box", "toy duck"])
def test_shipped_verdicts_reproduce_in_physics_today(name):
    """The stored verdicts are re-checked, not trusted: the best held grasps still hold in a fresh nominal
    trial and the first failed candidates still fail (the pool was built by the same deterministic trial)."""
    e = find_object(name)
    pool = load_grasp_pool(e.grasps_file)
    rig = GripperRig(load_target(name))
    held = verify_grasps(rig, pool.T_obj_grasp[:3], pool.width[:3], VerifyConfig(n_perturbed=0))
    assert held.held.all(), name
    failed = np.flatnonzero(~pool.held)[:3]
    if len(failed):
        res = verify_grasps(rig, pool.T_obj_grasp[failed], pool.width[failed], VerifyConfig(n_perturbed=0))
        assert not res.held.any(), name


@pytest.mark.slow
def test_200_candidates_sampled_and_verified(tmp_path):
    """200 candidates are sampled and physics-verified (their time is measured by `karl bench grasps`)."""
    from karl.grasping import build_grasp_pool
    from karl.objects import register_object
    from karl.objects.builtin import make_soda_can

    src = tmp_path / "can.obj"
    make_soda_can().export(src)
    e = register_object(src, "timing can", units="m", mass=0.37, registry=tmp_path / "reg")
    pool = build_grasp_pool(e, n=200, seed=5, save=False, refine_top=0)
    assert len(pool) == 200 and pool.n_held >= 150
