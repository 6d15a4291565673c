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
    ap.add_argument("--physics", action="store_true", help="confirm every closure in MuJoCo physics")
    args = ap.parse_args()
    print(json.dumps(evaluate_stage(args.stage, episodes=args.episodes, physics_check=args.physics), indent=2))
