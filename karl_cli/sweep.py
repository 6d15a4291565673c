"""``karl sweep``: one curriculum run per seed as Ray tasks, and a summary over the seeds."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from karl.control.curriculum import load_curriculum
from karl.control.sweep import SWEEP_FILE, parse_seeds, run_sweep
from karl.control.train import parse_stage_range
from karl_cli.common import check_counts, check_output_dir, console, handle_errors, print_json


@handle_errors
def sweep_command(
    curriculum: Annotated[str, typer.Option(help="Curriculum: karl, earl, karl_no_ekf or earl_ekf.")] = "karl",
    seeds: Annotated[str, typer.Option(help="Seeds A..B (inclusive) or a comma list, e.g. 0..4 or 0,3,7.")] = "0..4",
    stage: Annotated[str | None, typer.Option("--stage", help="Stages N or A..B (default: all of the curriculum's).")] = None,
    address: Annotated[str | None, typer.Option(help="Ray cluster to run on, e.g. ray://HOST:10001 (default: start "
                                                     "a local Ray on this machine).")] = None,
    steps: Annotated[int | None, typer.Option(help="Env steps per stage (default: the stage's budget).")] = None,
    envs: Annotated[int | None, typer.Option(help="Parallel envs per seed (default: the curriculum's n_envs).")] = None,
    out: Annotated[Path | None, typer.Option(help="Sweep directory, one seed<k>/ run dir per seed "
                                                  "(default: runs/sweep/<curriculum>).")] = None,
    resume: Annotated[bool, typer.Option(help="Continue every seed from its checkpoints, skipping finished stages.")] = False,
    checkpoint_every: Annotated[int, typer.Option(help="Checkpoint interval per seed (env steps).")] = 500_000,
    num_cpus: Annotated[int | None, typer.Option(help="CPUs of the local Ray (default: one per seed, at most "
                                                      "this machine's).")] = None,
    cpus_per_seed: Annotated[float, typer.Option(help="CPUs Ray reserves for each seed's task.")] = 1.0,
    json_out: Annotated[bool, typer.Option("--json", help="Print the sweep summary as JSON.")] = False,
) -> None:
    """Train a curriculum once per seed on Ray; print each seed's success and their mean ± std."""
    from karl.errors import KarlError

    seed_list = parse_seeds(seeds)
    cur = load_curriculum(curriculum)
    stages = parse_stage_range(stage, len(cur.stages)) if stage is not None else None
    check_counts(steps=steps, envs=envs, checkpoint_every=checkpoint_every, num_cpus=num_cpus)
    out = out or Path("runs") / "sweep" / curriculum
    check_output_dir(out)

    def done(r: dict[str, Any]) -> None:
        if "error" in r:
            console.print(f"seed {r['seed']}: [red]failed[/] ({r['error']})", highlight=False)
        else:
            last = r["stages"][-1]
            console.print(f"seed {r['seed']}: stage {last['stage']} success {last['success_rate']:.1%} "
                          f"after {sum(s['steps'] for s in r['stages']):,} steps -> {r['run_dir']}", highlight=False)

    console.print(f"sweep {cur.name}: seeds {', '.join(map(str, seed_list))} on "
                  f"{address or 'a local Ray'}", highlight=False)
    summary = run_sweep(
        cur.name, seed_list, out, stages=stages, steps=steps, n_envs=envs, resume=resume,
        checkpoint_every=checkpoint_every, address=address, num_cpus=num_cpus, cpus_per_seed=cpus_per_seed,
        on_seed_done=done,
    )
    if json_out:
        print_json({k: v for k, v in summary.items() if k != "runs"})
    elif summary["n_finished"]:
        console.print(
            f"success over {summary['n_finished']} seed(s): [bold]{summary['success_mean']:.1%} ± "
            f"{summary['success_std']:.1%}[/] (mean ± sample std), summary in {out / SWEEP_FILE}"
        )
    if summary["failed"]:
        raise KarlError(f"{len(summary['failed'])} of {len(seed_list)} seed(s) failed: "
                        + "; ".join(f"seed {k}: {v}" for k, v in summary["failed"].items()))
