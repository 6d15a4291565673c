"""``karl eval``: evaluate policies (``stage N``) and reproduce the paper's tables."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.progress import Progress

from karl.eval.stage_eval import evaluate_stage
from karl_cli.common import console, handle_errors, print_json, write_json_atomic

app = typer.Typer(help="Evaluate a policy on a curriculum stage, or reproduce a paper experiment.", no_args_is_help=True)


@app.command("stage")
@handle_errors
def stage_command(
    stage: Annotated[int, typer.Argument(help="Curriculum stage whose distribution is used.")],
    policy: Annotated[Path | None, typer.Option(help="Policy file (default: the shipped policy).")] = None,
    curriculum: Annotated[str, typer.Option(help="karl or earl.")] = "karl",
    episodes: Annotated[int, typer.Option(help="Number of episodes.")] = 1000,
    seed: Annotated[int, typer.Option(help="Random seed.")] = 0,
    envs: Annotated[int, typer.Option(help="Parallel envs.")] = 128,
    physics: Annotated[bool, typer.Option(help="Confirm each closure in MuJoCo physics (close + lift).")] = False,
    json_out: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
) -> None:
    """Success, timeout, collision, tracking-failure rates and time to grasp on stage N."""
    if episodes < 1:
        raise typer.BadParameter("--episodes must be ≥ 1")
    with Progress(console=console, transient=True) as prog:
        task = prog.add_task("episodes", total=episodes)
        res = evaluate_stage(
            stage, policy=policy, curriculum=curriculum, episodes=episodes, seed=seed, n_envs=envs,
            physics_check=physics, on_progress=lambda done, total: prog.update(task, completed=done),
        )
    if json_out:
        print_json(res)
    else:
        for k, v in res.items():
            console.print(f"{k:>26}: {v:.2f}" if isinstance(v, float) else f"{k:>26}: {v}")


def _show_table(res: dict) -> None:
    from rich.table import Table

    table = Table(title=res["title"], title_justify="left")
    for col in ("row", "method", "success % (paper)", "timeout", "collision", "tracking", "grasp fail", "median s"):
        table.add_column(col, justify="left" if col in ("row", "method") else "right")
    for c in res["rows"]:
        paper = f" ({c['paper_success_pct']:.2f})" if c["paper_success_pct"] is not None else ""
        table.add_row(
            c["row"], c["label"], f"{c['success_pct']:.2f}{paper}", f"{c['timeout_pct']:.2f}",
            f"{c['collision_pct']:.2f}", f"{c['tracking_failure_pct']:.2f}", f"{c['grasp_failure_pct']:.2f}",
            f"{c['median_time_to_grasp_s']:.2f}",
        )
    console.print(table)
    per_row = ", ".join(f"{k}: {v}" for k, v in res["episodes_per_row"].items())
    console.print(f"episodes per row and method — {per_row}; seed {res['seed']}; "
                  f"closures {'confirmed in physics' if res['physics_check'] else 'by the kinematic grasp test'}")


def _experiment_command(name: str, help_text: str):
    def cmd(
        episodes: Annotated[int | None, typer.Option(
            help="Episodes per row and method (default: the paper's count, 1000; rows with their own count scale "
                 "with it).")] = None,
        seed: Annotated[int, typer.Option(help="Random seed (every method meets the same episodes).")] = 0,
        envs: Annotated[int, typer.Option(help="Parallel envs.")] = 128,
        physics: Annotated[bool, typer.Option(help="Confirm each closure in MuJoCo physics (close + lift).")] = False,
        out: Annotated[Path | None, typer.Option(help="Also write the table as JSON to this file.")] = None,
        json_out: Annotated[bool, typer.Option("--json", help="Print the table as JSON.")] = False,
    ) -> None:
        from karl.errors import KarlError
        from karl.eval.experiments import run_experiment

        if envs < 1:
            raise KarlError(f"--envs must be ≥ 1 (got {envs})")
        with Progress(console=console, transient=True) as prog:
            task = prog.add_task(name, total=None)
            res = run_experiment(
                name, episodes=episodes, seed=seed, n_envs=envs, physics_check=physics,
                on_progress=lambda cell, done, total: prog.update(task, description=cell, completed=done, total=total),
            )
        if out is not None:
            write_json_atomic(out, res)
        if json_out:
            print_json(res)
        else:
            _show_table(res)

    cmd.__doc__ = help_text
    return handle_errors(cmd)


for _name, _help in {
    "speed": "Experiment A: object speeds 3-15 cm/s and random motion (KARL vs EARL).",
    "time-limit": "Experiment B: success within 35 ... 5 s (KARL vs EARL).",
    "workspace": "Experiment C: workspaces W_A, W_B, W_EARL, W_KARL (KARL vs EARL).",
    "tracking-loss": "Experiment D: line / random / forced tracking loss / overall (KARL vs EARL).",
    "ablation": "Experiment E: EARL, old curriculum + EKF, KARL without EKF, KARL (trained ablations, plus test-time variants).",
}.items():
    app.command(_name, help=_help + " Rows and methods: karl/config/experiments.toml.")(
        _experiment_command(_name, _help)
    )
