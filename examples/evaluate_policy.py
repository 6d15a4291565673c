"""Evaluate the shipped KARL policy on the final curriculum stage, the way `karl eval stage 5` does.

    python examples/evaluate_policy.py --episodes 200
"""

import argparse
import json

from karl.eval.stage_eval import evaluate_stage

if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--stage", type=int, default=5)
    ap.add_argument("--judge", default="physics", choices=("physics", "kinematic"),
                    help="grasp judge: physics (close, lift, hold in MuJoCo) or the training judge")
    ap.add_argument("--object", default=None, help="object name or set (builtin, heldout, all, ...)")
    args = ap.parse_args()
    res = evaluate_stage(args.stage, episodes=args.episodes, judge=args.judge, objects=args.object)
    print(json.dumps(res, indent=2))
