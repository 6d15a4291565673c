"""Copy a finished curriculum run into ``assets/policies/`` with its training recipe."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from karl.control.policy import read_policy_file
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
    """Copy the last stage's policy to ``dest/<curriculum>.pt``; write ``<curriculum>.json`` beside it."""
    run_dir, dest = Path(run_dir), Path(dest)
    summaries = stage_summaries(run_dir)
    if not summaries:
        raise KarlError(f"{run_dir} holds no finished stage (no stage*/summary.json)")
    last = stage_dir(run_dir, len(summaries) - 1) / POLICY_FILE
    read_policy_file(last)  # validate before shipping
    dest.mkdir(parents=True, exist_ok=True)
    target = dest / f"{curriculum}.pt"
    shutil.copyfile(last, target)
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
    }
    (dest / f"{curriculum}.json").write_text(json.dumps(record, indent=2))
    return target
