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


def method_settings(cfg, meta: dict[str, Any]):
    """Keep what belongs to the *method* a policy was trained with: its control rate and its
    pose source while the object is out of view (EKF for KARL, last seen pose for EARL).
    The task distribution (motions, workspace, time limit, blackouts) stays the stage's."""
    name, stage = meta.get("curriculum"), meta.get("stage")
    if name is None or stage is None:
        return cfg
    trained = load_curriculum(name).stage(int(stage)).env_config()
    return cfg.replace(control_hz=trained.control_hz, lost_pose_source=trained.lost_pose_source)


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
    path = Path(policy) if policy else default_policy_path(curriculum)
    pol = KarlPolicy.load(path)
    cfg = method_settings(st.env_config(), pol.meta).replace(physics_check=physics_check)
    res = run_episodes(
        policy_controller(pol), cfg, episodes, n_envs=n_envs, seed=seed, reward_weights=st.reward,
        on_progress=on_progress,
    )
    return {"curriculum": curriculum, "stage": stage, "policy": str(path), "seed": seed,
            "physics_check": physics_check, **res.as_dict()}
