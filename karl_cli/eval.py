"""``karl eval``: evaluate policies (``stage N``) and reproduce the paper's tables."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.progress import Progress

from karl.eval.stage_eval import evaluate_stage
from karl_cli.common import console, handle_errors, not_done, print_json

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


for _name, _help in {
    "speed": "Experiment A: object speeds 3-15 cm/s and random motion.",
    "time-limit": "Experiment B: success within 35 ... 5 s.",
    "workspace": "Experiment C: workspaces W_A, W_B, W_EARL, W_KARL.",
    "tracking-loss": "Experiment D: line / random / tracking-loss scenarios.",
    "ablation": "Experiment E: EARL, old curriculum, no EKF, KARL.",
}.items():

    def _make(name: str):
        def cmd() -> None:
            not_done(f"`karl eval {name}`", "the evaluation issue")

        return cmd

    app.command(_name, help=_help + " (not implemented yet)")(_make(_name))
