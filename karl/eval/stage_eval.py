"""``karl eval stage N``: judge any policy on a curriculum stage's distribution."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from karl.control.curriculum import load_curriculum
from karl.control.policy import KarlPolicy
import numpy as np

from karl.eval.episodes import EvalResult, policy_controller, run_episodes, summarise
from karl.objects.sets import resolve_objects


def default_policy_path(curriculum: str) -> Path:
    from karl.assets import policy_path

    return policy_path(curriculum)


#: Env settings that belong to the *method*, not to the task: kept from the policy's training.
METHOD_KEYS = ("control_hz", "lost_pose_source", "lost_target", "reacquire", "grasp_guard", "max_seeded_attempts",
               "lost_control")


def method_settings(cfg, meta: dict[str, Any], obs_layout: int | None = None):
    """Keep what belongs to the *method* a policy was trained with (:data:`METHOD_KEYS`: control
    rate, pose source while lost — EKF for KARL, last seen pose for EARL —, the target while lost
    (recovery view or grasp), re-registration, the
    premature-grasp guard) and the observation layout it reads.  The task distribution (motions,
    workspace, time limit, blackouts, objects, judge) stays ``cfg``'s."""
    if obs_layout is not None:
        cfg = cfg.replace(obs_layout=obs_layout)
    name, stage = meta.get("curriculum"), meta.get("stage")
    if name is None or stage is None:
        return cfg
    trained = load_curriculum(name).stage(int(stage)).env_config()
    return cfg.replace(**{k: getattr(trained, k) for k in METHOD_KEYS})


def evaluate_stage(
    stage: int,
    *,
    policy: Path | None = None,
    curriculum: str = "karl",
    episodes: int = 1000,
    seed: int = 0,
    n_envs: int = 128,
    judge: str = "physics",
    objects: str | None = None,
    lost_control: str | None = None,
    on_progress=None,
) -> dict[str, Any]:
    """Evaluate a policy (default: the curriculum's shipped one) on ``episodes`` episodes of ``stage``'s
    distribution, judged by ``judge`` (``physics`` by default; ``kinematic`` is the training judge).

    ``lost_control`` (``policy`` or ``look_at``, :data:`karl.task.config.LOST_CONTROLS`) sets who moves the
    arm while the pose is lost; ``None`` keeps the setting the policy was trained with (the tables run
    KARL with ``look_at``, ``config/experiments.toml``)."""
    cur = load_curriculum(curriculum)
    st = cur.stage(stage)
    path = Path(policy) if policy else default_policy_path(curriculum)
    pol = KarlPolicy.load(path)
    cfg = method_settings(st.env_config(), pol.meta, pol.obs_layout).replace(judge=judge)
    if lost_control is not None:
        cfg = cfg.replace(lost_control=lost_control)  # EnvConfig validates the name
    names = resolve_objects(objects or cfg.object)
    split = np.full(len(names), episodes // len(names))
    split[: episodes % len(names)] += 1
    parts, done = [], 0
    for j, (name, n) in enumerate(zip(names, split.tolist())):
        if n == 0:
            continue
        parts.append(run_episodes(
            policy_controller(pol), cfg.replace(object=name), n, n_envs=n_envs, seed=seed, row=j,
            reward_weights=st.reward,
            on_progress=(lambda d, t, b=done: on_progress(b + d, episodes)) if on_progress else None,
        ))
        done += n
    res = EvalResult.concat(parts)
    out = {"curriculum": curriculum, "stage": stage, "policy": str(path), "seed": seed, "judge": judge,
           "lost_control": cfg.lost_control, "conditions": {**res.conditions, "objects": names}, **res.as_dict()}
    out["conditions"].pop("object", None)
    if len(names) > 1:
        out["per_object"] = {nm: summarise(p) for nm, p in zip(names, parts)}
    return out
