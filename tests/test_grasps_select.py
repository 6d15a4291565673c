"""SelectBestGrasp: flip symmetry, reachability, hysteresis, batch = single."""

from __future__ import annotations

import numpy as np
import pytest

from karl.geometry import make_T, random_quat, rotvec_to_quat
from karl.grasping import GraspSelectionConfig, SelectBestGrasp, grasp_distances, select_grasps
from karl.grasping.select import FLIP_Z

DOWN = np.diag([1.0, -1.0, -1.0])  # TCP z pointing down


def _grasp(p, R=DOWN):
    return make_T(np.asarray(p, float), R)


def test_distance_is_flip_symmetric():
    rng = np.random.default_rng(0)
    Ttcp = make_T(rng.normal(size=3), random_quat(rng))
    Tg = make_T(rng.normal(size=3), random_quat(rng))
    D, _ = grasp_distances(Ttcp[None], Tg[None, None], 0.1)
    D2, _ = grasp_distances(Ttcp[None], (Tg @ FLIP_Z)[None, None], 0.1)
    assert D[0, 0] == pytest.approx(D2[0, 0])
    # a grasp rotated by π about its z is at distance 0 from the TCP
    D0, flip = grasp_distances(Tg[None], (Tg @ FLIP_Z)[None, None], 0.1)
    assert D0[0, 0] == pytest.approx(0.0, abs=1e-7) and flip[0, 0]


def test_picks_closest_and_returns_the_closer_flip():
    T_obj = make_T(np.array([0.5, 0.0, 0.05]), np.eye(3))
    pool = np.stack([_grasp([0, 0, 0.05]), _grasp([0.03, 0, 0.05])])
    tcp = T_obj @ pool[1] @ FLIP_Z  # at grasp 1, flipped
    idx, T = select_grasps(T_obj[None], tcp[None], pool, np.array([-1]), return_pose=True)
    assert idx[0] == 1
    assert np.allclose(T[0], tcp, atol=1e-9)


def test_reachability_rejects_from_below_and_under_the_table():
    T_obj = make_T(np.array([0.5, 0.0, 0.05]), np.eye(3))
    up = np.diag([1.0, -1.0, -1.0]) @ np.diag([1.0, -1.0, -1.0])  # z up: approach from below
    below = _grasp([0.0, 0.0, -0.08])  # TCP under the table
    far = _grasp([1.0, 0.0, 0.05])  # out of reach
    ok = _grasp([0.0, 0.0, 0.06])
    pool = np.stack([_grasp([0, 0, 0], up), below, far, ok])
    tcp = T_obj @ pool[0]
    assert select_grasps(T_obj[None], tcp[None], pool, np.array([-1]))[0] == 3
    assert select_grasps(T_obj[None], tcp[None], pool[:3], np.array([-1]))[0] == -1
    assert select_grasps(T_obj[None], tcp[None], np.zeros((0, 4, 4)), np.array([-1]))[0] == -1


def test_hysteresis_keeps_the_current_grasp():
    cfg = GraspSelectionConfig(hysteresis=0.02)
    pool = np.stack([_grasp([-0.03, 0, 0.06]), _grasp([0.03, 0, 0.06])])
    T_obj = make_T(np.array([0.5, 0.0, 0.05]), np.eye(3))
    sel = SelectBestGrasp(pool, cfg)
    rng = np.random.default_rng(0)
    picks = []
    for _ in range(50):  # TCP jitters around the midpoint: no flickering
        tcp = T_obj @ _grasp([rng.normal(0, 0.004), 0, 0.06])
        picks.append(sel(T_obj, tcp)[0])
    assert len(set(picks)) == 1
    # clearly closer to the other grasp: switch
    other = 1 - picks[0]
    tcp = T_obj @ pool[other] @ make_T(np.array([0.0, 0.0, -0.002]), np.eye(3))
    assert sel(T_obj, tcp)[0] == other
    sel.reset()
    assert sel.current == -1


def test_batch_equals_single_and_checks_shapes():
    rng = np.random.default_rng(3)
    N, G = 16, 40
    pool = np.stack([
        _grasp(rng.uniform(-0.04, 0.04, 3), make_T(np.zeros(3), rotvec_to_quat(rng.normal(size=3) * 0.5))[:3, :3] @ DOWN)
        for _ in range(G)
    ])
    T_obj = np.stack([make_T(np.array([0.5, 0, 0.06]) + rng.normal(0, 0.05, 3), rotvec_to_quat([0, 0, rng.uniform(-3, 3)]))
                      for _ in range(N)])
    tcp = np.stack([make_T(np.array([0.5, 0, 0.3]) + rng.normal(0, 0.05, 3), DOWN) for _ in range(N)])
    cur = rng.integers(-1, G, N)
    idx = select_grasps(T_obj, tcp, pool, cur)
    for n in range(N):
        s = SelectBestGrasp(pool)
        s.current = int(cur[n])
        assert s(T_obj[n], tcp[n])[0] == idx[n]
    with pytest.raises(ValueError, match="T_world_tcp"):
        select_grasps(T_obj, tcp[:3], pool, cur)
    with pytest.raises(ValueError, match="current_idx"):
        select_grasps(T_obj, tcp, pool, cur[:3])


def test_object_frame_fast_path_equals_world_frame_path():
    """select_grasps computes costs in the object frame unless a reach_fn needs world poses."""
    from karl.geometry import make_T, random_quat
    from karl.grasping.select import select_grasps

    rng = np.random.default_rng(7)
    N, G = 64, 30
    T_wo = make_T(rng.uniform([0.3, -0.3, 0.05], [0.7, 0.3, 0.4], (N, 3)), random_quat(rng, N))
    T_wt = make_T(rng.uniform([0.3, -0.3, 0.1], [0.7, 0.3, 0.6], (N, 3)), random_quat(rng, N))
    T_og = make_T(rng.normal(0, 0.03, (G, 3)), random_quat(rng, G))
    cur = rng.integers(-1, G, N)
    fast, T_fast = select_grasps(T_wo, T_wt, T_og, cur, return_pose=True)
    slow, T_slow = select_grasps(T_wo, T_wt, T_og, cur, return_pose=True,
                                 reach_fn=lambda T: np.ones(T.shape[:2], bool))
    assert np.array_equal(fast, slow)
    assert np.allclose(T_fast, T_slow)


def test_pruned_kernel_matches_the_full_numpy_scoring_near_the_grasps_with_hysteresis_and_scores():
    """The compiled selector skips grasps that cannot win (position part, then the angle's chord, against
    the current grasp's cost minus the hysteresis); with TCPs close to the grasps, where that pruning bites,
    and the previous pick as the current grasp, it must choose exactly as the numpy path that scores every
    grasp (world poses, reach tests by ``reach_fn``), step after step."""
    from karl.geometry import make_T, random_quat, rotvec_to_quat
    from karl.grasping.select import BatchedGraspSelector

    rng = np.random.default_rng(11)
    N, G = 96, 60
    T_wo = make_T(rng.uniform([0.3, -0.3, 0.05], [0.6, 0.3, 0.2], (N, 3)), random_quat(rng, N))
    T_og = make_T(rng.normal(0, 0.04, (G, 3)), random_quat(rng, G))
    scores = rng.uniform(0, 1, G)
    for cfg, sc in ((GraspSelectionConfig(hysteresis=0.01), None),
                    (GraspSelectionConfig(hysteresis=0.02, score_weight=0.01), scores)):
        fast_sel = BatchedGraspSelector(T_og, cfg, sc)
        T_wt = T_wo @ T_og[rng.integers(0, G, N)]  # start on a grasp each
        cur_fast = np.full(N, -1)
        cur_slow = cur_fast.copy()
        switches = 0
        for _ in range(25):  # a random walk of the TCP among the grasps
            T_wt = T_wt @ make_T(rng.normal(0, 0.01, (N, 3)), rotvec_to_quat(rng.normal(0, 0.15, (N, 3))))
            fast, T_fast = fast_sel(T_wo, T_wt, cur_fast)
            slow = select_grasps(T_wo, T_wt, T_og, cur_slow, cfg, scores=sc,
                                 reach_fn=lambda T: np.ones(T.shape[:2], bool))
            assert np.array_equal(fast, slow)
            switches += int((fast != cur_fast).sum())
            cur_fast, cur_slow = fast, slow
        assert switches > N  # the picks moved: the hysteresis and the bound were both exercised
