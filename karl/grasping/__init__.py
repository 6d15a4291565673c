"""Grasping: grasp pools (antipodal sampling + MuJoCo verification), selection, outcome.

* :class:`GraspGenerator` — protocol for grasp proposal; :class:`AntipodalSampler` implements
  it here (the paper uses Contact-GraspNet, which does not run on these machines).
* :func:`build_grasp_pool` — sample, verify in physics (close, lift, shake), rank, store.
* :func:`load_target` — an object (name, alias or primitive) with its verified pool loaded;
  :func:`with_grasp_pool` does the same for a spec already at hand.
* :class:`SelectBestGrasp` / :func:`select_grasps` / :func:`select_grasp_targets` — closest reachable grasp with hysteresis,
  symmetric under the gripper's 180° flip.
* :func:`grasp_held` / :func:`grasp_outcome` — held or empty from the finger opening.
"""

from karl.grasping.outcome import finger_opening, grasp_held, grasp_outcome
from karl.grasping.pool import (
    GraspPool,
    GraspPoolError,
    build_grasp_pool,
    load_grasp_pool,
    load_target,
    save_grasp_pool,
    with_grasp_pool,
)
from karl.grasping.sampling import AntipodalSampler, GraspGenerator, GraspSet, SamplerConfig
from karl.grasping.select import (
    BatchedGraspSelector,
    GraspSelectionConfig,
    SelectBestGrasp,
    grasp_distances,
    grasp_reachable,
    select_grasp_targets,
    select_grasps,
)
from karl.grasping.verify import VerifyConfig, VerifyResult, hold_rate, run_trial, verify_grasps

__all__ = [
    "AntipodalSampler",
    "BatchedGraspSelector",
    "GraspGenerator",
    "GraspPool",
    "GraspPoolError",
    "GraspSelectionConfig",
    "GraspSet",
    "SamplerConfig",
    "SelectBestGrasp",
    "VerifyConfig",
    "VerifyResult",
    "build_grasp_pool",
    "finger_opening",
    "grasp_distances",
    "grasp_held",
    "grasp_outcome",
    "grasp_reachable",
    "hold_rate",
    "load_grasp_pool",
    "load_target",
    "run_trial",
    "save_grasp_pool",
    "select_grasp_targets",
    "select_grasps",
    "verify_grasps",
    "with_grasp_pool",
]
