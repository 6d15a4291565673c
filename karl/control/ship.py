"""Copy a finished curriculum run into ``assets/policies/`` with its training recipe."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from karl.control.policy import CHECKSUM_KEY, read_policy_file, resave_policy_file
from karl.control.train import SUMMARY_FILE, final_policy, stage_dir
from karl.errors import KarlError
from karl.sim.config import recorded_finger_stall


def stage_summaries(run_dir: Path) -> list[dict[str, Any]]:
    """The finished stages' summaries of a run, in stage order (tails not included: :func:`run_summaries`)."""
    out = []
    k = 0
    while (stage_dir(run_dir, k) / SUMMARY_FILE).is_file():
        out.append(json.loads((stage_dir(run_dir, k) / SUMMARY_FILE).read_text()))
        k += 1
    return out


def run_summaries(run_dir: Path) -> list[dict[str, Any]]:
    """Every finished part of a run in training order: each stage, then its finished tails in order
    (``"tail": k``, 1-based)."""
    out = []
    for k, summary in enumerate(stage_summaries(run_dir)):
        out.append(summary)
        t = 1
        while (stage_dir(run_dir, k, t) / SUMMARY_FILE).is_file():
            out.append({**json.loads((stage_dir(run_dir, k, t) / SUMMARY_FILE).read_text()), "tail": t})
            t += 1
    return out


def _training_judge(curriculum: str, part: dict[str, Any]) -> str:
    """The grasp judge a run's part trained with, from its curriculum (``?`` when it cannot be told)."""
    from karl.control.curriculum import load_curriculum

    try:
        stage = load_curriculum(curriculum).stage(int(part["stage"]))
        t = int(part.get("tail") or 0)
        return (stage.tail_stage(t) if t else stage).env_config().judge
    except (KarlError, KeyError, ValueError):  # a curriculum or stage this checkout no longer has
        return "?"


def part_label(part: dict[str, Any]) -> str:
    """``"5"`` for a stage, ``"5 (tail)"`` for its first tail, ``"5 (tail 2)"`` for the second, …"""
    t = int(part.get("tail") or 0)
    return f"{part['stage']}" + ("" if t == 0 else " (tail)" if t == 1 else f" (tail {t})")


def ship_policy(run_dir: Path, curriculum: str, dest: Path, evaluation: dict[str, Any] | None = None) -> Path:
    """Write the last stage's policy to ``dest/<curriculum>.pt``; write ``<curriculum>.json`` beside it.

    The shipped file always carries a weights checksum and a provenance record: a run trained
    before karl recorded provenance gets one computed now (``"recorded_at": "ship"``: the
    commit, config hashes and library versions at shipping time, not necessarily those of
    training).  The weights are unchanged.
    """
    run_dir, dest = Path(run_dir), Path(dest)
    summaries = stage_summaries(run_dir)
    if not summaries:
        raise KarlError(f"{run_dir} holds no finished stage (no stage*/summary.json)")
    last = final_policy(run_dir, len(summaries) - 1)
    parts = run_summaries(run_dir)
    dest.mkdir(parents=True, exist_ok=True)
    target = resave_policy_file(last, dest / f"{curriculum}.pt", recorded_at="ship", with_configs=True)
    shipped = read_policy_file(target)  # validate what was written
    record = {
        "curriculum": curriculum,
        "command": f"karl train --stage 0..{len(summaries) - 1} --curriculum {curriculum} --seed {summaries[0]['seed']}",
        "stages": [
            {**{k: s[k] for k in ("stage", "steps", "wall_s", "promoted", "success_rate", "episodes", "outcomes")},
             **({"tail": int(s["tail"])} if s.get("tail") else {})}
            for s in parts
        ],
        "total_steps": sum(s["steps"] for s in parts),
        "total_wall_s": sum(s["wall_s"] for s in parts),
        "evaluation": evaluation or {},
        "weights_sha256": shipped[CHECKSUM_KEY],
        "provenance": shipped["meta"]["provenance"],
    }
    (dest / f"{curriculum}.json").write_text(json.dumps(record, indent=2))
    return target


def _conditions(e: dict[str, Any]) -> str:
    """The conditions of one evaluation entry, as far as its record gives them."""
    c = e.get("conditions") or {}
    if not c:
        return "first milestone's task and judge (docs/eval.md)"
    objs = c.get("objects", [])
    own = c.get("method_settings") or {}
    servo = ", look-at servo while lost" if own.get("lost_control") == "look_at" else ""
    judge = e.get("judge", c.get("judge"))
    rule = recorded_finger_stall(judge, c)
    stall = f" (finger stall {rule})" if rule else ""
    return (f"{len(objs)} objects, {c.get('limit_profile')}, {judge} judge{stall}, "
            f"{c.get('perception')}{servo}, seed {e.get('seed')}; `{e.get('command', '')}`")


def write_readme(dest: Path, records: dict[str, dict[str, Any]], extra: str = "") -> Path:
    """``assets/policies/README.md`` from the shipped records: per policy the task it was trained on, the
    commands, steps and wall time per stage, the training seeds and why this one was shipped, the
    provenance, and each evaluation number with the conditions it was measured under."""
    lines = [
        "# Shipped policies",
        "",
        "Written by `scripts/ship_real_task.py` from the records beside each file (`<name>.json`); no number here",
        "is typed by hand.  Every policy was trained by this repository's code on this project's 2-core CPU machine",
        "(no GPU).  Files are plain tensors (`torch.load(weights_only=True)`) with a checksum of their weights and",
        "the provenance of their training: the SB3 `ActorCriticPolicy` weights and the VecNormalize observation",
        "statistics; see `karl/control/policy.py`.",
        "",
    ]
    for name, rec in records.items():
        prov = rec.get("provenance") or {}
        task = rec.get("task") or ("first milestone's task (1 rad/s joints, one-step keypoint closure, one cylinder, "
                                   "observation layout 1): not retrained on the real task yet")
        lines += [f"## `{name}.pt`", "", f"Trained on: {task}.", ""]
        commit = prov.get("git_commit")
        if commit:
            lines += [f"Provenance: recorded at {prov.get('recorded_at')}, commit `{commit[:12]}`"
                      f"{' (working tree dirty)' if prov.get('git_dirty') else ''}, observation layout "
                      f"{prov.get('obs_layout')}; weights SHA-256 `{str(rec.get('weights_sha256', ''))[:16]}…`.", ""]
        lines += ["Commands:", "", *[f"    {c}" for c in rec.get("commands", [rec["command"]])], "",
                  f"{rec['total_steps']:,} env steps, {rec['total_wall_s'] / 60:.1f} min wall clock in total.", ""]
        seeds = rec.get("training_seeds") or {}
        if seeds:
            lines += [f"Training seeds finished: {', '.join(sorted(seeds))}; shipped: seed {rec.get('shipped_seed')} "
                      f"({rec.get('shipped_because')}).", ""]
        lines += ["| stage | steps | wall (s) | promoted | training judge | rolling success (training) |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for st in rec["stages"]:
            label = part_label(st)
            lines.append(
                f"| {label} | {st['steps']:,} | {st['wall_s']:.0f} | {'yes' if st['promoted'] else 'budget'} "
                f"| {_training_judge(rec['curriculum'], st)} | {100 * st['success_rate']:.1f} % |"
            )
        ev = rec.get("evaluation") or {}
        if ev:
            lines += ["", "Evaluation on the final stage's distribution (every closure judged in MuJoCo physics; the "
                      "policy keeps its own control rate and lost-object pose source):", "",
                      "| distribution | episodes | success [95 % CI] | timeout | collision | tracking failure "
                      "| median time to grasp | conditions |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
            for label, e in ev.items():
                ci = e.get("success_ci95") or [None, None]
                ci_s = f" [{ci[0]:.1f}, {ci[1]:.1f}]" if ci[0] is not None else ""
                med = e.get("median_time_to_grasp_s")
                lines.append(
                    f"| {label} | {e.get('episodes', '–')} | {e['success_pct']:.1f} %{ci_s} | {e['timeout_pct']:.1f} % "
                    f"| {e['collision_pct']:.1f} % | {e['tracking_failure_pct']:.1f} % "
                    f"| {'–' if med is None else f'{med:.2f} s'} | {_conditions(e)} |"
                )
        lines.append("")
    if extra:
        lines += [extra, ""]
    path = Path(dest) / "README.md"
    path.write_text("\n".join(lines))
    return path
