"""``karl train``: run curriculum stages (``--stage 3`` or ``--stage 0..5``)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.live import Live
from rich.table import Table

from karl.control.curriculum import load_curriculum
from karl.control.ship import part_label
from karl.control.train import POLICY_FILE, StageProgress, parse_stage_range, stage_dir, train_stages
from karl_cli.common import check_counts, check_output_dir, check_seed, console, handle_errors, print_json


def _table(p: StageProgress) -> Table:
    t = Table(title=f"stage {p.stage}", show_header=True, header_style="bold")
    t.add_column("steps")
    t.add_column("steps/s")
    t.add_column("success")
    t.add_column("episodes")
    t.add_column("ep len")
    for k in p.terms:
        t.add_column(k)
    t.add_row(
        f"{p.steps:,}/{p.total:,}", f"{p.steps_per_s:,.0f}", f"{p.success_rate:.1%}", f"{p.episodes:,}",
        f"{p.mean_ep_len:.0f}", *[f"{v:+.2f}" for v in p.terms.values()],
    )
    return t


@handle_errors
def train_command(
    stage: Annotated[str, typer.Option("--stage", help="Stage N or range A..B (inclusive), e.g. 0..5.")] = "0",
    curriculum: Annotated[str, typer.Option(help="Curriculum: karl (six stages), earl (three), or the ablations karl_no_ekf, earl_ekf.")] = "karl",
    steps: Annotated[int | None, typer.Option(help="Env steps per stage (default: the stage's budget).")] = None,
    envs: Annotated[int | None, typer.Option(help="Parallel envs (default: the curriculum's n_envs).")] = None,
    seed: Annotated[int, typer.Option(help="Random seed.")] = 0,
    resume: Annotated[bool, typer.Option(help="Continue an interrupted run from its checkpoint.")] = False,
    out: Annotated[Path | None, typer.Option(help="Run directory (default: runs/<curriculum>).")] = None,
    checkpoint_every: Annotated[int, typer.Option(help="Checkpoint interval (env steps).")] = 500_000,
    json_out: Annotated[bool, typer.Option("--json", help="Print the stage summaries as JSON.")] = False,
) -> None:
    """Train curriculum stages with PPO; each stage starts from the previous stage's policy."""
    cur = load_curriculum(curriculum)
    stages = parse_stage_range(stage, len(cur.stages))
    check_counts(steps=steps, envs=envs, checkpoint_every=checkpoint_every)
    check_seed(seed)
    out = out or Path("runs") / curriculum
    check_output_dir(out)
    def plain(p: StageProgress) -> None:  # log lines when stderr is not a terminal
        console.print(
            f"stage {p.stage} steps {p.steps} sps {p.steps_per_s:.0f} success {p.success_rate:.3f} "
            f"episodes {p.episodes} len {p.mean_ep_len:.1f} " + " ".join(f"{k}={v:+.2f}" for k, v in p.terms.items()),
            highlight=False,
        )

    if console.is_terminal:
        with Live(console=console, refresh_per_second=2, transient=False) as live:
            results = train_stages(
                cur, stages, out, steps=steps, n_envs=envs, seed=seed, resume=resume,
                checkpoint_every=checkpoint_every, on_progress=lambda p: live.update(_table(p)),
            )
    else:
        results = train_stages(
            cur, stages, out, steps=steps, n_envs=envs, seed=seed, resume=resume,
            checkpoint_every=checkpoint_every, on_progress=plain,
        )
    if json_out:
        print_json(results)
    else:
        for r in results:
            console.print(
                f"stage {part_label(r)}: {r['steps']:,} steps in {r['wall_s']:.0f} s, success {r['success_rate']:.1%}"
                f"{' (promoted)' if r['promoted'] else ''} -> {stage_dir(out, r['stage'], r.get('tail', 0)) / POLICY_FILE}"
            )
