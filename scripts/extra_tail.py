"""Train one more tail of KARL's final stage from a finished policy, to test a change of the tail's env or
weights without retraining the curriculum (the experiments of 2026-12-24 in docs/control.md).

    .venv/bin/python scripts/extra_tail.py --env '{"lost_control": "look_at"}' --steps 1500000 \
        --out runs/tail_lookat [--policy assets/policies/karl.pt] [--seed 1] [--reward '{"collision": 60}']

The curriculum is `karl/config/curriculum_karl.toml` with a tail appended to its last stage (the stage's env
and weights, with `--env` and `--reward` overriding; defaults: the last tail's weights).  The tail trains
from `--policy` with `karl.control.train.train_stage` into `<out>/stage5/tail<k>/` (its policy, checkpoint and
summary, as `karl train` writes them); `<out>/curriculum.toml` keeps the curriculum it used.  Evaluate the result
with `karl eval stage 5 --policy <out>/stage5/tail<k>/policy.pt --lost-control look_at` and `karl bench losses
--policy …`.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from karl.control.curriculum import load_curriculum  # noqa: E402
from karl.control.train import train_stage  # noqa: E402


def toml_table(d: dict) -> str:
    """An inline TOML table of strings, numbers and booleans."""
    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        return json.dumps(str(v))
    return "{ " + ", ".join(f"{k} = {value(v)}" for k, v in d.items()) + " }"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="{}", help="JSON object: env keys of the new tail")
    ap.add_argument("--reward", default=None, help="JSON object: reward weights of the new tail (default: the last tail's)")
    ap.add_argument("--steps", type=int, default=1_500_000)
    ap.add_argument("--policy", type=Path, default=ROOT / "assets/policies/karl.pt")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    base = load_curriculum("karl")
    last = base.stages[-1]
    reward = json.loads(args.reward) if args.reward else (dict(last.tails[-1].reward) if last.tails else {})
    text = (ROOT / "karl/config/curriculum_karl.toml").read_text().rstrip()
    if not text.endswith("]"):
        raise SystemExit("the last stage of curriculum_karl.toml must end with its tail array")
    tail = f"  {{ steps = {args.steps}, env = {toml_table(json.loads(args.env))}, reward = {toml_table(reward)} }},\n]"
    text = text[:-1] + tail + "\n"
    args.out.mkdir(parents=True, exist_ok=True)
    cfg = args.out / "curriculum.toml"
    cfg.write_text(text)
    cur = load_curriculum("karl", path=cfg)  # validated here, before any training
    k = len(cur.stages[-1].tails)
    t0, last_print = time.time(), [0]

    def report(p) -> None:
        if p.steps - last_print[0] >= 100_000:
            last_print[0] = p.steps
            print(json.dumps({"steps": p.steps, "steps_per_s": round(p.steps_per_s), "success": round(p.success_rate, 3),
                              "wall_s": round(time.time() - t0)}), flush=True)

    s = train_stage(cur, len(cur.stages) - 1, args.out, seed=args.seed, tail=k, init_policy=args.policy,
                    tensorboard=False, on_progress=report)
    print(json.dumps({key: s[key] for key in ("steps", "wall_s", "success_rate", "episodes", "outcomes")}))


if __name__ == "__main__":
    main()
