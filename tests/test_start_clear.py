"""Every episode starts clear of collisions: an arm start that touches the object or the scene is redrawn
from the episode's own stream (``BatchedEnv._clear_start``)."""

import numpy as np


def test_no_episode_starts_in_collision_and_clear_starts_are_kept():
    """The speed table's 3 cm/s cell on the cereal box (seed 9000, 84 episodes) drew 3 arm starts that touch
    the 280 mm box: they are redrawn from the episode's own stream; every other start is the episode's
    first draw, and the redraws repeat for the same seed."""
    from karl.eval.experiments import get_experiment
    from karl.sim import keyed_random as kr
    from karl.task.env import BatchedEnv

    exp = get_experiment("speed")
    method = next(m for m in exp.methods if m.name == "karl")
    cfg = exp.env_config(exp.rows[0], method).replace(object="cereal box", judge="kinematic")
    qs = []
    for _ in range(2):
        sim = BatchedEnv(84, cfg, seed=9000, row=4)
        try:
            assert not sim._collides(np.arange(84)).any()
            first = sim.home + cfg.start_noise * (2.0 * kr.uniform(sim.keys, 0, kr.Stream.START, 6) - 1.0)
            kept = np.all(np.isclose(sim.q, first), axis=1)
            qs.append(sim.q.copy())
        finally:
            sim.close()
        assert 1 <= (~kept).sum() <= 8, (~kept).sum()
    np.testing.assert_array_equal(qs[0], qs[1])
