"""Copy a finished curriculum run into ``assets/policies/`` with its training recipe."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from karl.control.policy import CHECKSUM_KEY, read_policy_file, resave_policy_file
from karl.control.train import POLICY_FILE, SUMMARY_FILE, stage_dir
from karl.errors import KarlError


def stage_summaries(run_dir: Path) -> list[dict[str, Any]]:
    out = []
    k = 0
    while (stage_dir(run_dir, k) / SUMMARY_FILE).is_file():
        out.append(json.loads((stage_dir(run_dir, k) / SUMMARY_FILE).read_text()))
        k += 1
    return out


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
    last = stage_dir(run_dir, len(summaries) - 1) / POLICY_FILE
    dest.mkdir(parents=True, exist_ok=True)
    target = resave_policy_file(last, dest / f"{curriculum}.pt", recorded_at="ship", with_configs=True)
    shipped = read_policy_file(target)  # validate what was written
    record = {
        "curriculum": curriculum,
        "command": f"karl train --stage 0..{len(summaries) - 1} --curriculum {curriculum} --seed {summaries[0]['seed']}",
        "stages": [
            {k: s[k] for k in ("stage", "steps", "wall_s", "promoted", "success_rate", "episodes", "outcomes")}
            for s in summaries
        ],
        "total_steps": sum(s["steps"] for s in summaries),
        "total_wall_s": sum(s["wall_s"] for s in summaries),
        "evaluation": evaluation or {},
        "weights_sha256": shipped[CHECKSUM_KEY],
        "provenance": shipped["meta"]["provenance"],
    }
    (dest / f"{curriculum}.json").write_text(json.dumps(record, indent=2))
    return target


def write_readme(dest: Path, records: dict[str, dict[str, Any]], extra: str = "") -> Path:
    """``assets/policies/README.md`` from the shipped records (commands, steps, wall time, rates)."""
    lines = [
        "# Shipped policies",
        "",
        "Trained by this repository's code on this project's 2-core CPU machine (no GPU), seed 0.",
        "Files are plain tensors (`torch.load(weights_only=True)`): the SB3 `ActorCriticPolicy` weights",
        "and the VecNormalize observation statistics; see `karl/control/policy.py`.",
        "",
    ]
    for name, rec in records.items():
        lines += [
            f"## `{name}.pt`",
            "",
            "Commands:",
            "",
            *[f"    {c}" for c in rec.get("commands", [rec["command"]])],
            "",
            f"{rec['total_steps']:,} env steps, {rec['total_wall_s'] / 60:.1f} min wall clock in total.",
            "",
            "| stage | steps | wall (s) | promoted | rolling success (training, kinematic test) |",
            "| --- | --- | --- | --- | --- |",
        ]
        for s in rec["stages"]:
            lines.append(
                f"| {s['stage']} | {s['steps']:,} | {s['wall_s']:.0f} | {'yes' if s['promoted'] else 'budget'} "
                f"| {100 * s['success_rate']:.1f} % |"
            )
        ev = rec.get("evaluation") or {}
        if ev:
            lines += ["", "Evaluation (`karl eval stage N --physics --episodes 1000 --seed 1`: every closure "
                      "confirmed in MuJoCo physics; the policy keeps its own control rate and lost-object "
                      "pose source):", ""]
            lines += ["| distribution | success | timeout | collision | tracking failure | grasp failure | median time to grasp |",
                      "| --- | --- | --- | --- | --- | --- | --- |"]
            for label, e in ev.items():
                lines.append(
                    f"| {label} | {e['success_pct']:.1f} % | {e['timeout_pct']:.1f} % | {e['collision_pct']:.1f} % "
                    f"| {e['tracking_failure_pct']:.1f} % | {e['grasp_failure_pct']:.1f} % "
                    f"| {e['median_time_to_grasp_s']:.2f} s |"
                )
        lines.append("")
    if extra:
        lines += [extra, ""]
    path = Path(dest) / "README.md"
    path.write_text("\n".join(lines))
    return path
