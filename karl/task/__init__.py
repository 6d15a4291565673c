"""The dynamic-grasping task: the batched env above the world layer.

``karl.sim`` is the world (scene, kinematics, motions, collisions, physics); this package is what
makes it a task: episode state, the observation, the eight reward terms, terminations and the
grasp judge, with the SB3 ``VecEnv`` and gymnasium views on top.  Read :mod:`karl.task.env` for
the step, one named stage of the paper's loop after another.
"""
