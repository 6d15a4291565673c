"""Ship the real-task runs of scripts/train_real_task.sh into assets/policies/, with their records.

    .venv/bin/python scripts/ship_real_task.py [--episodes 500] [--seed 9000] [--runs runs/real]
                                               [--only karl,earl] [--choose 0 --because TEXT] [--from-report DIR | --no-eval]

For each curriculum with finished runs (``runs/real/<curriculum>_s<seed>/``, every stage's
``summary.json`` present) this script

1. picks the run to ship: with several training seeds the one whose final training success rate is the
   median (never chosen by a test-set number); ``--choose SEED`` overrides;
2. copies its last stage's policy to ``assets/policies/<curriculum>.pt`` through
   :func:`karl.control.ship.ship_policy` (weights checksum and provenance added);
3. evaluates the shipped file on its final stage's distribution, physics-judged, over the built-in objects
   and over the held-out shapes (``--episodes`` each, evaluation seed ``--seed``) — or takes those two rows
   from the per-object table of a ``karl eval all`` report (``--from-report DIR``: ``objects.json``, the same
   distribution, evaluated after shipping) — and writes the record
   ``assets/policies/<curriculum>.json``: the training commands, seeds, steps and wall time per stage, git
   commit and config hashes (provenance), and every evaluation number with its conditions;
4. rewrites ``assets/policies/README.md`` from the records.

No number in a record is typed by hand: everything comes from the run folders and the evaluation.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from karl.control.ship import run_summaries, ship_policy, stage_summaries, write_readme  # noqa: E402
from karl.control.curriculum import load_curriculum  # noqa: E402
from karl.eval.stage_eval import evaluate_stage  # noqa: E402

CURRICULA = ("karl", "earl", "karl_no_ekf", "earl_ekf")


def finished_runs(runs: Path, curriculum: str) -> dict[int, Path]:
    """``{training seed: run folder}`` of the runs whose every stage (and each of its tails) finished."""
    cur = load_curriculum(curriculum)
    n_parts = len(cur.stages) + sum(len(st.tails) for st in cur.stages)
    out = {}
    for d in sorted(runs.glob(f"{curriculum}_s*")):
        if not d.is_dir():
            continue
        try:
            seed = int(d.name.rsplit("_s", 1)[1])
        except ValueError:
            continue
        if len(stage_summaries(d)) == len(cur.stages) and len(run_summaries(d)) == n_parts:
            out[seed] = d
    return out


def median_seed(runs: dict[int, Path]) -> int:
    """The seed whose final-stage training success rate is the median (lower median for an even count)."""
    final = sorted((run_summaries(d)[-1]["success_rate"], s) for s, d in runs.items())
    return final[(len(final) - 1) // 2][1]


def evaluate(cur: str, target: Path, n_stages: int, args: argparse.Namespace) -> dict:
    """The shipped file on its final stage's distribution, built-in objects and held-out shapes."""
    evaluation = {}
    for label, objects in (("built-in objects", "builtin"), ("held-out shapes", "heldout")):
        t0 = time.perf_counter()
        res = evaluate_stage(n_stages - 1, policy=target, curriculum=cur, episodes=args.episodes, seed=args.seed,
                             n_envs=args.envs, judge="physics", objects=objects)
        res["eval_wall_s"] = time.perf_counter() - t0
        res["command"] = (f"karl eval stage {n_stages - 1} --curriculum {cur} --policy {target.name} "
                          f"--object {objects} --episodes {args.episodes} --seed {args.seed} --judge physics")
        evaluation[label] = res
        print(f"{cur}, {label}: success {res['success_pct']:.1f} %", file=sys.stderr)
    return evaluation


def report_evaluation(report: Path, cur: str, target: Path) -> dict:
    """The rows of ``report/objects.json`` for method ``cur``, checked to be of the shipped file."""
    from karl.control.policy import read_policy_file

    table = json.loads((report / "objects.json").read_text())
    run = json.loads((report / "run.json").read_text())
    sha = read_policy_file(target)["weights_sha256"]
    evaluated = [p for p in run.get("policies", []) if Path(p["file"]).name == target.name]
    if evaluated and evaluated[0].get("weights_sha256") not in (None, sha):
        raise SystemExit(f"{report} evaluated another {target.name} than the one shipped now; rerun karl eval all")
    from karl.eval.experiments import get_experiment

    own = {m.name: dict(m.env) for m in get_experiment(table.get("experiment", "objects")).methods}
    out = {}
    for cell in table["rows"]:
        if cell["method"] == cur:
            # the row's own objects (its per-object table), not the whole table's; the method's own settings
            # (config/experiments.toml: e.g. lost_control = "look_at", the servo while lost)
            conditions = {**table["conditions"], "objects": list(cell.get("per_object") or table["conditions"]["objects"]),
                          "method_settings": own.get(cur, {})}
            out[cell["row"]] = {**cell, "conditions": conditions, "seed": table["seed"],
                                "judge": table["judge"], "command": f"karl eval all --out {report} (objects table)",
                                "episodes_per_row": table["episodes_per_row"]}
    if not out:
        raise SystemExit(f"{report}/objects.json has no rows for {cur}")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=Path, default=ROOT / "runs" / "real")
    ap.add_argument("--dest", type=Path, default=ROOT / "assets" / "policies")
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--seed", type=int, default=9000)
    ap.add_argument("--envs", type=int, default=128)
    ap.add_argument("--only", default=",".join(CURRICULA))
    ap.add_argument("--choose", type=int, default=None, help="training seed to ship (default: the median)")
    ap.add_argument("--because", default="no reason given", help="why --choose overrides the median (kept in the record)")
    ap.add_argument("--from-report", type=Path, default=None, help="take the evaluation from DIR/objects.json")
    ap.add_argument("--no-eval", action="store_true", help="ship and write the record without an evaluation")
    args = ap.parse_args(argv)
    records = {}
    for cur in [c.strip() for c in args.only.split(",") if c.strip()]:
        runs = finished_runs(args.runs, cur)
        if not runs:
            print(f"{cur}: no finished run in {args.runs}; skipped", file=sys.stderr)
            continue
        chosen = args.choose if args.choose in runs else median_seed(runs)
        run = runs[chosen]
        target = ship_policy(run, cur, args.dest)
        n_stages = len(stage_summaries(run))
        evaluation = {}
        if args.from_report is not None:
            evaluation = report_evaluation(args.from_report, cur, target)
        elif not args.no_eval:
            evaluation = evaluate(cur, target, n_stages, args)
        record_path = args.dest / f"{cur}.json"
        record = json.loads(record_path.read_text())
        record["evaluation"] = evaluation
        record["training_seeds"] = {str(s): {"run": str(d.relative_to(ROOT) if d.is_relative_to(ROOT) else d),
                                             "final_training_success": run_summaries(d)[-1]["success_rate"],
                                             "total_steps": sum(x["steps"] for x in run_summaries(d)),
                                             "total_wall_s": sum(x["wall_s"] for x in run_summaries(d))}
                                    for s, d in runs.items()}
        stages = f"0..{n_stages - 1}"
        record["commands"] = [
            f"bash scripts/train_real_task.sh {chosen} {cur}",
            f"# = karl train --stage {stages} --curriculum {cur} --seed {chosen} --out runs/real/{cur}_s{chosen} "
            f"(re-run with --resume after every stop)",
        ]
        record["shipped_seed"] = chosen
        record["shipped_because"] = ("the only finished training seed" if len(runs) == 1 else
                                     "median final-stage training success among the finished seeds"
                                     if args.choose is None else f"chosen with --choose: {args.because}")
        record["task"] = "real task (docs/task.md): cell_safe limits, grasp events, training objects, losses"
        record_path.write_text(json.dumps(record, indent=2))
        records[cur] = record
    if records:
        for cur in CURRICULA:  # the README lists every shipped policy, retrained or not
            p = args.dest / f"{cur}.json"
            if cur not in records and p.is_file():
                records[cur] = json.loads(p.read_text())
        # in the curricula's order (KARL, EARL, the ablations), whichever were shipped this time
        records = {cur: records[cur] for cur in CURRICULA if cur in records}
        write_readme(args.dest, records)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
