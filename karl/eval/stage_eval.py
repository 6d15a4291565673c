"""``karl eval stage N``: judge any policy on a curriculum stage's distribution."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from karl.control.curriculum import load_curriculum
from karl.control.policy import KarlPolicy
from karl.eval.episodes import policy_controller, run_episodes


def default_policy_path(curriculum: str) -> Path:
    from karl.assets import policy_path

    return policy_path(curriculum)


def evaluate_stage(
    stage: int,
    *,
    policy: Path | None = None,
    curriculum: str = "karl",
    episodes: int = 1000,
    seed: int = 0,
    n_envs: int = 128,
    physics_check: bool = False,
    on_progress=None,
) -> dict[str, Any]:
    cur = load_curriculum(curriculum)
    st = cur.stage(stage)
    cfg = st.env_config().replace(physics_check=physics_check)
    path = Path(policy) if policy else default_policy_path(curriculum)
    pol = KarlPolicy.load(path)
    res = run_episodes(
        policy_controller(pol), cfg, episodes, n_envs=n_envs, seed=seed, reward_weights=st.reward,
        on_progress=on_progress,
    )
    return {"curriculum": curriculum, "stage": stage, "policy": str(path), "seed": seed,
            "physics_check": physics_check, **res.as_dict()}
