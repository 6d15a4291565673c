"""One BatchedEnv over several objects (per-slot object tables) against MultiObjectEnv (one env per object).

Same seed, configs and actions: every step's observations, rewards, terminations, truncations, reward
terms and outcomes must be the same bit for bit, resets of finished envs included.
"""

import numpy as np
import pytest

from karl.control.curriculum import load_curriculum
from karl.errors import KarlError
from karl.task.env import BatchedEnv
from karl.task.kernels import SYMMETRY_CODES
from karl.task.multi import MultiObjectEnv, make_env
from karl.task.outcomes import OUTCOME_COLLISION, OUTCOME_SUCCESS

#: Objects of different pool sizes (147, 200, 101 grasps …), symmetries (none, z, full) and shapes.
OBJECTS = "toy duck, soda can, proc sphere 0, cereal box, proc capsule 1, box"
#: Per-env state compared after every step and reset.
STATE = ("outcome", "collision_kind", "collision_phase", "phase", "success", "time_to_grasp", "episode_index", "attempts",
         "closures", "premature", "lost_time", "visible", "has_pose", "dist", "rot_err", "q", "qvel")


def _pair(curriculum: str, stage: int, n: int, seed: int = 0, **over):
    st = load_curriculum(curriculum).stages[stage]
    cfg = st.env_config().replace(object=OBJECTS, **over)
    new = make_env(n, cfg, st.reward, seed=seed)
    old = make_env(n, cfg, st.reward, seed=seed, grouped=False)
    assert isinstance(new, BatchedEnv) and isinstance(old, MultiObjectEnv)
    return new, old


def _same(new, old, where: str) -> None:
    assert np.array_equal(new._obs, old._obs), f"{where}: observations"
    for k in STATE:
        assert np.array_equal(getattr(new, k), getattr(old, k), equal_nan=True), f"{where}: {k}"
    assert np.array_equal(new.episode_term_sums, old.episode_term_sums), f"{where}: episode terms"


def _actions(env, rng: np.random.Generator) -> np.ndarray:
    """Random actions; every other env steered by PBVS towards its grasp (so closures happen and
    some succeed), with noise."""
    from karl.control.pbvs import PBVSController

    a = rng.uniform(-1.0, 1.0, (env.n, 7))
    a[:, 6] = rng.uniform(-0.3, 1.0, env.n)
    steer = PBVSController().act(env)
    steer[:, :6] += 0.1 * rng.standard_normal((env.n, 6))
    a[::2] = steer[::2]
    return a


def _run(new, old, steps: int, seed: int = 1) -> np.ndarray:
    """Step both with the same actions, reset finished envs; returns the episode outcome counts."""
    rng = np.random.default_rng(seed)
    _same(new, old, "start")
    counts = np.zeros(6, int)
    for s in range(steps):
        a = _actions(new, rng)
        rn, ro = new.step(a), old.step(a)
        for k in ("obs", "reward", "terminated", "truncated"):
            assert np.array_equal(getattr(rn, k), getattr(ro, k)), f"step {s}: {k}"
        assert rn.terms.keys() == ro.terms.keys()
        for k in rn.terms:
            assert np.array_equal(rn.terms[k], ro.terms[k]), f"step {s}: term {k}"
        _same(new, old, f"step {s}")
        done = np.flatnonzero(rn.terminated | rn.truncated)
        counts += np.bincount(new.outcome[done], minlength=6)
        new.reset(done)
        old.reset(done)
        _same(new, old, f"reset after step {s}")
    return counts


def test_karl_stage5_batch_over_objects_matches_one_env_per_object():
    new, old = _pair("karl", 5, 17)  # 17 over 6 objects: blocks of 3, 3, 3, 3, 3, 2
    try:
        assert new.names == old.names and np.array_equal(new.bounds, old.bounds)
        assert np.array_equal(new.object_id, old.object_id)
        counts = _run(new, old, 150)
        assert counts.sum() >= 5 and counts[OUTCOME_SUCCESS] > 0  # episodes ended, some of them by a success
        # a re-run of chosen episodes (no counter advance) is the same too
        idx = np.array([0, 5, 16])
        ep = new.episode_index[idx]
        new.reset(idx, episodes=ep)
        for k, e, local in old._split(idx):  # MultiObjectEnv.reset takes no episode numbers: per object
            if local.size:
                e.reset(local, episodes=ep[new.object_id[idx] == k])
        _same(new, old, "re-run")
        assert new._next_episode == sum(e._next_episode for e in old.envs)
    finally:
        new.close()
        old.close()


def test_earl_stage2_batch_over_objects_matches_one_env_per_object():
    new, old = _pair("earl", 2, 13, seed=3)  # 10 Hz, last-seen pose, no re-registration
    try:
        counts = _run(new, old, 100, seed=2)
        assert counts.sum() > 5
    finally:
        new.close()
        old.close()


def test_complex_scene_occlusion_and_collisions_per_object_match():
    """Obstacles: occlusion rays cast per object group on each object's keypoints; wild starts (cleared of
    collisions at reset, the same way in both) and random actions collide, and what they touched is classified
    on each slot's own scene."""
    new, old = _pair("karl", 5, 8, scene="complex", start_noise=1.0)
    try:
        assert not new._collides(np.arange(new.n)).any()  # no episode starts in collision
        counts = _run(new, old, 120)
        assert counts[OUTCOME_COLLISION] > 0
    finally:
        new.close()
        old.close()


def test_a_batch_over_objects_has_no_single_object():
    new, old = _pair("karl", 5, 6)
    try:
        with pytest.raises(KarlError, match="6 objects"):
            _ = new.obj
        assert [g.obj.name for g in new.groups] == new.names
        assert [new.names[k] for k in new.object_id] == [e.obj.name for e in old.envs for _ in range(e.n)]
        # object k keys its episodes with row 1000 · row + k
        assert new.slot_row.tolist() == list(range(6))
        # each slot carries its own object's symmetry (duck none, can z, sphere full, …), read-only
        assert new.symmetry.tolist() == [SYMMETRY_CODES[new.objects[k].symmetric] for k in new.object_id]
        assert set(new.symmetry.tolist()) == {0, 1, 2}
        with pytest.raises(ValueError):
            new.symmetry[0] = 1
    finally:
        new.close()
        old.close()


def test_physics_judge_per_object_matches():
    """The physics judge: one per object, made when its first slot closes, same verdicts."""
    new, old = _pair("karl", 5, 6, judge="physics")
    try:
        _run(new, old, 50)
        assert len(new.closure_log) > 0
        assert sorted(new.closure_log) == sorted(c for e in old.envs for c in e.closure_log)
    finally:
        new.close()
        old.close()
