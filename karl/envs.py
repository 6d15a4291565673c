"""Gymnasium registration of karl's env: ``karl/DynamicGrasp-v0``.

``import karl`` registers it (this module is light: no simulator is imported until ``make``)::

    import gymnasium as gym
    import karl  # noqa: F401  (or: gym.make("karl:karl/DynamicGrasp-v0", ...))

    env = gym.make("karl/DynamicGrasp-v0", object="coffee cup", stage=5)

The keyword arguments are those of :func:`karl.task.gym_env.make_dynamic_grasp`.  The package also
declares the ``gymnasium.envs`` entry point (``karl = "karl.envs:register_envs"``), the hook
gymnasium's plugin loader of versions before 1.0 called at import; gymnasium 1.x no longer loads
plugins, hence the registration on import.  The env ends its episodes itself (``truncated`` at the
stage's time limit), so no ``TimeLimit`` wrapper is added.
"""

from __future__ import annotations

#: The registered id.
ENV_ID = "karl/DynamicGrasp-v0"


def register_envs() -> None:
    """Register :data:`ENV_ID` with gymnasium (idempotent)."""
    from gymnasium.envs.registration import register, registry

    if ENV_ID not in registry:
        register(id=ENV_ID, entry_point="karl.task.gym_env:make_dynamic_grasp")
