"""The batched env's contracts: gymnasium/SB3 checkers, determinism, resets, truncation."""

from pathlib import Path

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from karl.config import from_dict
from karl.task.observation import OBS_DIM, OBS_TERMS, obs_dim
from karl.errors import ConfigError, KarlError, UnknownNameError
from karl.task.config import EnvConfig, load_env_config
from karl.task.gym_env import KarlEnv
from karl.task.vec_env import KarlVecEnv


def test_observation_layout_width():
    assert OBS_DIM == 49 == sum(n for _, n in OBS_TERMS) == obs_dim(1)
    assert obs_dim(2) == 51 and KarlVecEnv(1).observation_space.shape == (51,)


def test_gymnasium_and_sb3_checkers_pass():
    check_env(KarlEnv(), skip_render_check=True)
    sb3_check_env(KarlEnv())


def _rollout(seed: int, n: int = 8, steps: int = 40):
    env = KarlVecEnv(n, seed=seed)
    rng = np.random.default_rng(123)
    obs = [env.reset()]
    rews, dones = [], []
    for _ in range(steps):
        o, r, d, _ = env.step(rng.uniform(-1, 1, (n, 7)).astype(np.float32))
        obs.append(o)
        rews.append(r)
        dones.append(d)
    return np.array(obs), np.array(rews), np.array(dones)


def test_same_seed_same_rollout_and_different_seed_differs():
    a, b = _rollout(3), _rollout(3)
    for x, y in zip(a, b):
        assert np.array_equal(x, y)
    c = _rollout(4)
    assert not np.array_equal(a[0], c[0])


def test_reset_of_one_env_leaves_the_others_untouched():
    env = KarlVecEnv(4, seed=0)
    env.reset()
    for _ in range(5):
        env.step(np.zeros((4, 7), np.float32))
    sim = env.sim
    q_before = sim.q.copy()
    p_before = sim.motion.p_world_obj.copy()
    sim.reset(np.array([2]))
    keep = [0, 1, 3]
    assert np.array_equal(sim.q[keep], q_before[keep])
    assert np.array_equal(sim.motion.p_world_obj[keep], p_before[keep])
    assert not np.array_equal(sim.motion.p_world_obj[2], p_before[2])


def test_time_limit_truncation_sets_terminal_observation_and_timelimit_flag():
    cfg = load_env_config().replace(episode_time=1.0, terminate_on_collision=False)
    env = KarlVecEnv(3, cfg, seed=0)
    env.reset()
    a = np.zeros((3, 7), np.float32)
    a[:, 6] = -1  # never close
    for k in range(cfg.max_steps):
        obs, r, done, infos = env.step(a)
    assert done.all()
    for i, info in enumerate(infos):
        assert info["TimeLimit.truncated"] is True
        assert info["outcome"] == "timeout"
        assert info["terminal_observation"].shape == env.observation_space.shape
        # auto-reset: the returned observation is the new episode's first one
        assert not np.array_equal(info["terminal_observation"], obs[i])
    assert (env.sim.steps == 0).all()


def test_collision_terminates_without_timelimit_flag():
    env = KarlVecEnv(1, seed=0)
    env.reset()
    env.sim.q[0] = env.sim.home + np.array([0.0, 0.9, 0.0, 0.0, 0.0, 0.0])  # drive the arm into the table
    a = np.zeros((1, 7), np.float32)
    a[0, 1] = 1.0
    for _ in range(40):
        _, _, done, infos = env.step(a)
        if done[0]:
            break
    assert done[0]
    assert infos[0]["outcome"] == "collision"
    assert infos[0]["TimeLimit.truncated"] is False
    assert infos[0]["collision_kind"] == "arm_object"  # the lowered forearm meets the object beside it first
    assert infos[0]["collision_phase"] == "open"  # during the approach, the gripper open


def test_collision_kind_tells_the_palm_on_the_object_from_a_finger_grasp():
    """The object well ahead of the gripper is no collision; the object 6 cm behind the TCP, against
    the palm, is a hand–object collision; an arm link on the table is arm–static."""
    from karl.sim.collisions import COLLISION_KINDS, classify_collision

    env = KarlVecEnv(1, seed=0)
    env.reset()
    sim = env.sim
    T_world_tcp = sim.T_world_tcp()[0]
    qpos = np.tile(sim.info.home_qpos, (1, 1))
    sim._write_states(qpos)
    oa = sim.info.object_qpos_adr

    def kind_at(p_world: np.ndarray) -> str:
        q = qpos[0].copy()
        q[oa : oa + 3] = p_world
        return COLLISION_KINDS[classify_collision(sim.model, sim.data, q, sim._is_pad, sim._is_obj,
                                                  sim.info.geom_is_robot, sim._is_hand)]

    approach = T_world_tcp[:3, 2]
    assert kind_at(T_world_tcp[:3, 3] + 0.3 * approach) == "none"  # well ahead of the gripper
    assert kind_at(T_world_tcp[:3, 3] - 0.06 * approach) == "hand_object"


def test_grasp_at_the_selected_grasp_pose_succeeds_kinematically():
    """Place the TCP exactly on the target grasp of a static object and close: the closure takes the
    2F-85's closing time, then succeeds (kinematic judge), with lift and hold counted as time."""
    from karl.geometry import invert
    from karl.sim.kinematics import solve_ik

    cfg = load_env_config().replace(
        motions={"static": 1.0}, oracle_noise=False, object_start="near"
    )
    env = KarlVecEnv(1, cfg, seed=0)
    env.reset()
    sim = env.sim
    T_goal = sim.true_T_world_obj()[0] @ sim.T_obj_target[0]
    q, err = solve_ik(T_goal @ invert(sim.T_tool0_tcp), sim.q[0])
    assert err < 1e-5
    sim.q[0] = q
    a = np.zeros((1, 7), np.float32)
    env.step(a)  # one still step at the grasp pose: the TCP's measured speed is zero again
    a[0, 6] = 1.0
    steps = 0
    while True:
        _, r, done, infos = env.step(a)
        steps += 1
        if done[0]:
            break
    assert infos[0]["outcome"] == "success" and infos[0]["is_success"]
    assert steps == int(np.ceil(sim.closing_time / cfg.dt - 1e-9)) + 1  # the closing step + the closing time
    assert infos[0]["time_to_grasp"] == pytest.approx((steps + 1) * cfg.dt + sim.lift_time)  # + the still step
    assert r[0] > 10  # the grasp bonus dominates


def test_visibility_is_true_at_home_and_false_when_looking_away():
    env = KarlVecEnv(1, load_env_config().replace(motions={"static": 1.0}, object_start="near"), seed=0)
    env.reset()
    env.step(np.zeros((1, 7), np.float32))
    assert env.sim.visible[0]
    env.sim.q[0, 0] += np.pi  # turn the base around
    env.step(np.zeros((1, 7), np.float32))
    assert not env.sim.visible[0]


@pytest.mark.parametrize("n", [0, -3])
def test_non_positive_env_counts_are_rejected(n):
    with pytest.raises(KarlError, match="positive"):
        KarlVecEnv(n)


def test_bad_config_values_name_the_value_and_the_allowed_ones():
    base = load_env_config()
    with pytest.raises(UnknownNameError, match="'swirl'.*allowed"):
        base.replace(motions={"swirl": 1.0})
    with pytest.raises(UnknownNameError, match="W_EARL"):
        base.replace(workspace="W_Z")
    with pytest.raises(UnknownNameError, match="complex"):
        base.replace(scene="kitchen")
    with pytest.raises(ConfigError, match="unknown key"):
        from_dict(EnvConfig, {"version": 1, "objetc": "box"})


def test_malformed_config_file_is_a_clear_error(tmp_path: Path):
    bad = tmp_path / "env.toml"
    bad.write_text("version = 1\nmotions = { linear = \n")
    with pytest.raises(ConfigError, match="malformed TOML"):
        load_env_config(bad)
    missing = tmp_path / "nope.toml"
    with pytest.raises(ConfigError, match="not found"):
        load_env_config(missing)


@pytest.mark.parametrize("objects", ["cylinder", "builtin"])
def test_collision_worker_process_gives_identical_steps(objects):
    """Worker + work sharing (the main process takes chunks from the back) = the in-process pass, for one
    object and for a batch over the six built-ins (chunks that straddle object blocks)."""
    from karl.sim.collisions import CHUNK

    n = 5 * CHUNK + 7  # several chunks and a ragged one, so both processes compute some
    cfg = load_env_config().replace(start="random", start_noise=1.0, object=objects)
    a = KarlVecEnv(n, cfg, seed=5)
    b = KarlVecEnv(n, cfg.replace(collision_worker=True), seed=5)
    try:
        assert b.sim._worker is not None and len(b.sim.objects) == (1 if objects == "cylinder" else 6)
        a.reset()
        b.reset()
        rng = np.random.default_rng(0)
        n_coll = 0
        for _ in range(40):
            act = rng.uniform(-1, 1, (n, 7)).astype(np.float32)
            oa, ra, da, _ = a.step(act)
            ob, rb, db, _ = b.step(act)
            assert np.array_equal(oa, ob) and np.array_equal(ra, rb) and np.array_equal(da, db)
            assert np.array_equal(a.sim.collision, b.sim.collision)
            n_coll += a.sim.collision.sum()
        # one pass where the main process joins at once: both halves computed, flags unchanged
        w, sim = b.sim._worker, b.sim
        sim._write_worker_states()
        w.start()
        here = w.help(sim._worker_scenes)
        assert np.array_equal(w.wait(), sim._mujoco_pass())
        assert 0 < here < n
        assert n_coll > 0  # the comparison covered real collisions
    finally:
        a.close()
        b.close()


def test_complex_scene_occlusion_rays_match_per_env_reference():
    """In scenes with obstacles the occlusion rays run inside the MuJoCo pass on one scratch
    MjData; they must agree with casting them on a separate MjData per env."""
    import mujoco

    from karl.geometry import transform_points
    from karl.perception.oracle import occluded_keypoints

    cfg = load_env_config().replace(scene="complex", start="random", start_noise=1.0)
    env = KarlVecEnv(24, cfg, seed=3)
    sim = env.sim
    rng = np.random.default_rng(1)
    hidden = 0
    for _ in range(15):
        env.step(rng.uniform(-1, 1, (24, 7)).astype(np.float32))
        kp = transform_points(sim.true_T_world_obj(), sim.kp_obj)
        occ = np.zeros(kp.shape[:2], bool)
        coll = sim._mujoco_pass(occ)
        datas = [mujoco.MjData(sim.model) for _ in range(24)]
        for d, qp in zip(datas, sim._qpos):
            d.qpos[:] = qp
            mujoco.mj_kinematics(sim.model, d)
            mujoco.mj_camlight(sim.model, d)
        ref = occluded_keypoints(sim.model, datas, sim.info.camera, kp, sim.info.object_body)
        assert np.array_equal(occ, ref)
        hidden += occ.sum()
        assert coll.shape == (24,)
    assert hidden > 0  # some keypoints were behind the shelf, the wall or the robot
